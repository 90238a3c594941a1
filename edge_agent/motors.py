"""The motor boundary: the cart's four CiA 402 drives on CAN, behind one small interface.

``MotorBus`` is what the edge loop speaks: joint angles in (``send_setpoint``), joint angles out
(``actual_joints``), plus ``hold``, ``quick_stop``, ``check_ready`` and drive faults. ``CanopenMotorBus``
is its one real implementation, a CANopen master built on ``canopen`` over python-can. Tests and the demo
run it unchanged against the simulated drives of ``sim.drives`` (python-can's ``virtual`` bus in-process,
or ``sim.can_gateway`` over socketcand from another process); a cart uses ``socketcan``.

What the master sets up on every drive (CiA 301 / CiA 402), all with 11-bit identifiers:

- NMT: PRE-OPERATIONAL while it configures over SDO, OPERATIONAL once the PDOs are mapped;
- RPDO1 = controlword 0x6040 + target position 0x607A, event-driven (acted on at reception, not at the
  next SYNC); TPDO1 = statusword 0x6041 + position actual value 0x6064 on every SYNC; PDOs 2–4 off;
- SYNC every ``sync_period_s`` and heartbeats both ways every ``heartbeat_period_s``: the master's own
  (0x700 + ``master_node_id``) and SYNC from its watch thread, not from a kernel timer, so that a frozen
  edge process falls silent; the drives' (0x1017), which that thread consumes;
- the safety pair: consumer heartbeat 0x1016 watching the master with a 3× margin, abort connection
  option 0x6007 = quick stop, and the quick stop option code 0x605A (``quick_stop_option``; read back,
  logged and shown per drive). A master that dies, freezes, hangs up its bus or loses its cable stops
  every drive within three heartbeat periods without any help from this process;
- profile position mode (0x6060 = 1). A set-point is the CiA 402 handshake: controlword bit 4 (new
  set-point) with bit 5 (change set immediately) goes out at once, and bit 4 is cleared in the receive
  thread when statusword bit 12 (set-point acknowledge) comes back on the next TPDO, so the caller never
  waits for the drive.

What the master watches (the safety rules of this boundary; DESIGN §4's last layer):

- every drive's CiA 402 state, from every statusword. Every set-point and hold controlword carries
  "enable operation" (bits 0–3 set), which re-enables a drive in QUICK STOP ACTIVE whose 0x605A is 5–8
  (transition 16). So nothing but ``quick_stop`` is ever sent to a drive whose newest statusword is not
  OPERATION ENABLED, and a drive that leaves OPERATION ENABLED while enabled latches a ``DriveFaultError``
  naming it and its state ("node 3 (roller a) is in QUICK STOP ACTIVE (its stop input or watchdog): check
  it, then reset"). Only ``enable()``, the operator's reset and new enable, walks a drive back, through
  SWITCH ON DISABLED, never by transition 16. With 0x605A 1–4 (the default, 2) a quick-stopped drive ends
  switched off, where no controlword but the enable sequence can move it at all;
- every drive's heartbeat: one that stays away for three periods latches a fault whether or not a
  set-point is due, and one that says the drive left NMT OPERATIONAL (or rebooted) does at once;
- freshness: a report is fresh when it arrived within ``3 × heartbeat_period_s`` (at least five SYNC
  periods) by the receive thread's clock *and* by the frame's own bus timestamp, so that a backlog read
  after the edge was frozen is history, not news. A position that is not fresh is unknown
  (``actual_joints`` raises, ``drive_status`` says so), and no command is sent on it;
- its own heartbeat: a gap longer than the drives' consumer time (the edge was frozen or starved) means
  every drive has quick-stopped on it. Until each drive has reported again, nothing is sent, and the
  fault latched names what the drives report (EMCY 0x8130, lost heartbeat, at node N), or the gap itself.

The watch thread and the receive thread run under SCHED_FIFO (``realtime_priority``) where the OS
permits it; a refusal is logged (``services.realtime``).

Exceptions::

    MotorError                      anything the motor bus cannot do; the message says what to check
     ├── DriveNotRespondingError    (also a TimeoutError) drives that did not answer or report, named
     ├── DriveFaultError            a drive reported or showed a fault (``kind``: EMCY, state, heartbeat …)
     └── MotorBusClosedError        the bus was closed (or crashed) and cannot be used again

canopen and python-can errors become these in one place, ``_translate``, always ``raise … from exc``.
Interfaces are chosen by name from ``BUS_FACTORIES`` (``virtual``, ``socketcan``, ``socketcand``) with
lazy imports.
"""

from __future__ import annotations

import contextlib
import difflib
import enum
import functools
import logging
import socket
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from types import TracebackType
from typing import cast

import can
import canopen
from canopen import objectdictionary as od
from canopen.emcy import EmcyError
from canopen.nmt import NMT_STATES
from canopen.pdo import PdoMap

from edge_agent.cia402 import (
    CW_CHANGE_IMMEDIATELY,
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_HALT,
    CW_NEW_SETPOINT,
    CW_QUICK_STOP,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    PROFILE_POSITION,
    SW_SETPOINT_ACK,
    PowerState,
    od_record,
    od_variable,
    quick_stop_stays_active,
)
from edge_agent.config import CanConfig
from services.cart import DriveSpec, counts_to_joints, joints_to_counts
from services.config import ConfigError
from services.domain import Joints
from services.realtime import make_current_thread_realtime

log = logging.getLogger(__name__)

ABORT_CONNECTION_QUICK_STOP = 3  # 0x6007: what a drive does when it loses the master
CIA402_PROFILE = 402  # low 16 bits of 0x1000 on a CiA 402 drive
NMT_OPERATIONAL = 0x05  # the state byte of a heartbeat in NMT OPERATIONAL
NMT_BOOT_UP = 0x00
EMCY_HEARTBEAT_LOST = 0x8130
# A drive's consumer time of the master's heartbeat, and the master's of the drives', in periods.
HEARTBEAT_MARGIN = 3

# How often the receive thread checks whether it should stop: bounds how long close() takes.
_NOTIFIER_CYCLE_S = 0.05
OE = PowerState.OPERATION_ENABLED

# The controlword that moves a drive one step from each state towards OPERATION ENABLED (CiA 402
# transitions 12, 2, 3, 4 and 15). QUICK STOP ACTIVE goes back through SWITCH ON DISABLED, never by
# transition 16 (which 0x605A 1–4 forbid anyway). States missing here change on their own.
_TOWARDS_ENABLED: dict[PowerState, int] = {
    PowerState.QUICK_STOP_ACTIVE: CW_DISABLE_VOLTAGE,
    PowerState.SWITCH_ON_DISABLED: CW_SHUTDOWN,
    PowerState.READY_TO_SWITCH_ON: CW_SWITCH_ON,
    PowerState.SWITCHED_ON: CW_ENABLE_OPERATION,
    PowerState.FAULT: CW_FAULT_RESET,
}


class DriveFaultKind(enum.StrEnum):
    """What the master saw (the ``kind`` label of ``bilivla_edge_drive_faults_total``)."""

    EMCY = "emcy"  # the drive reported an emergency
    STATE = "state"  # it is not in OPERATION ENABLED while it should be, or in FAULT without an EMCY
    HEARTBEAT = "heartbeat"  # its heartbeat stayed away: a silent drive
    NO_STATUS = "no_status"  # heartbeats, but no statusword / position (TPDO1)
    NMT = "nmt"  # it left NMT OPERATIONAL or rebooted
    MASTER = "master"  # the master's own heartbeat stopped (frozen or starved edge), or it cannot send


class MotorError(RuntimeError):
    """Base of every motor-bus failure; the message names the drive and says what to check."""


class DriveNotRespondingError(MotorError, TimeoutError):
    """Drives did not answer in time; ``labels`` names them (``"node 3 (roller a)"``)."""

    def __init__(self, labels: Sequence[str], detail: str = "did not answer") -> None:
        self.labels = tuple(labels)
        super().__init__(f"{_join(self.labels)} {detail}: check power and CAN wiring")


class DriveFaultError(MotorError):
    """A drive reported a fault or showed one (``kind``); ``node_id`` is None for the master's own."""

    def __init__(
        self,
        message: str,
        *,
        node_id: int | None,
        kind: DriveFaultKind,
        code: int | None = None,
        state: PowerState | None = None,
    ) -> None:
        self.node_id = node_id
        self.kind = kind
        self.code = code
        self.state = state
        super().__init__(message)

    @classmethod
    def from_emcy(cls, spec: DriveSpec, emcy: EmcyError, note: str = "") -> DriveFaultError:
        if emcy.code == EMCY_HEARTBEAT_LOST:
            description = "life guard or heartbeat error"  # CiA 301's name; canopen says "Monitoring"
        else:
            description = emcy.get_desc() or "manufacturer-specific"
        return cls(
            f"{spec.label} reported fault 0x{emcy.code:04X} ({description}, error register "
            f"0x{emcy.register:02X}){note}: {_fault_hint(emcy.code)}, then reset",
            node_id=spec.node_id,
            kind=DriveFaultKind.EMCY,
            code=emcy.code,
        )

    @classmethod
    def from_state(cls, spec: DriveSpec, state: PowerState, note: str = "") -> DriveFaultError:
        return cls(
            f"{spec.label} is in {state.label} ({state.why}){note}: check it, then reset",
            node_id=spec.node_id,
            kind=DriveFaultKind.STATE,
            state=state,
        )


class MotorBusClosedError(MotorError):
    """The motor bus was closed or crashed; make a new one to talk to the drives again."""


FaultListener = Callable[[DriveFaultError], None]


@dataclass(frozen=True, slots=True)
class DriveStatus:
    """One drive as the master sees it now (for EdgeState, ``bilivla status`` and the console)."""

    node_id: int
    label: str
    # CiA 402 state of its newest fresh statusword; None when there is none (unknown).
    state: PowerState | None
    # Its actual position, encoder counts; None when not fresh (unknown, never 0).
    position_counts: int | None
    # Seconds since its newest heartbeat; None before the first.
    heartbeat_age_s: float | None
    # NMT state of its newest heartbeat ("OPERATIONAL" …); None before the first.
    nmt_state: str | None
    # Its quick stop option code 0x605A as read back at connect (None: not read).
    quick_stop_option: int | None


def _fault_hint(code: int) -> str:
    if code == EMCY_HEARTBEAT_LOST:
        return "it lost the edge agent's heartbeat and stopped: check the CAN wiring and the edge's CPU load"
    hints = {
        0x2: "check the motor cable and whether the mechanism is blocked",
        0x3: "check the drive's power supply",
        0x4: "let the drive cool down and check its ventilation",
        0x8: "check the CAN wiring and that the edge agent's heartbeat reaches the drive",
    }
    return hints.get(code >> 12, "read the drive's error history (0x1003) with its vendor tool")


def _next_tick(tick: float, period: float, now: float) -> float:
    """The tick after ``tick``: one period on, or one period from ``now`` when that is already past."""
    return tick + period if tick + period > now else now + period


def _join(labels: Sequence[str]) -> str:
    return labels[0] if len(labels) == 1 else f"{', '.join(labels[:-1])} and {labels[-1]}"


class MotorBus(ABC):
    """The cart's drives as the edge loop sees them: joint angles (``Joints``, radians).

    Call ``connect()`` then ``enable()``; ``close()`` when done (or use it as a context manager,
    which connects on entry and closes on exit).

    Fault listeners run in the bus's receive or watch thread. They must return at once (hand the fault
    to another thread); they must never call ``enable()`` nor wait for a lock held by a thread inside
    ``enable()`` or ``check_ready()``, which wait for reports those threads deliver.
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
    def check_ready(self, wait_s: float | None = None) -> None:
        """Return when a set-point may be sent now; else raise why not: the first latched fault
        (``DriveFaultError``), a drive outside OPERATION ENABLED (``DriveFaultError``), not enabled
        (``MotorError``), or reports that are not fresh (``DriveNotRespondingError``). Reports that are
        not fresh are waited for up to ``wait_s`` (None: the bus's own freshness window), and a fault
        that arrives meanwhile is what is raised: the root cause, not its symptom."""

    @abstractmethod
    def send_setpoint(self, joints: Joints) -> None:
        """Command the drives to ``joints`` now, without waiting for them.

        Raises what ``check_ready()`` raises (without waiting), ``MotorError`` (CAN failure),
        ``MotorBusClosedError``; nothing is sent to any drive then.
        """

    @abstractmethod
    def actual_joints(self) -> Joints:
        """Where the drives are, from their latest reports.

        Raises ``DriveNotRespondingError`` (a report is not fresh: the position is unknown),
        ``MotorError``, ``MotorBusClosedError``.
        """

    @abstractmethod
    def drive_status(self) -> tuple[DriveStatus, ...]:
        """Every drive as the master sees it now. Never raises."""

    @abstractmethod
    def hold(self) -> None:
        """Stop where the drives are and stay enabled. Raises what ``check_ready()`` raises for a drive
        it could not halt (the others are halted), ``MotorError``, ``MotorBusClosedError``."""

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
        """Call ``listener`` with every new ``DriveFaultError`` (in the receive or watch thread)."""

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


class _SplitFrameFilter(logging.Filter):
    """python-can's socketcand client warns whenever a frame arrives split across two reads of the TCP
    stream, which is how TCP works under load, not a fault: one warning per frame would bury the log."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("Got incomplete message")


def _socketcand_bus(config: CanConfig) -> can.BusABC:
    from can.interfaces.socketcand import SocketCanDaemonBus

    socketcand_log = logging.getLogger("can.interfaces.socketcand")
    if not any(isinstance(f, _SplitFrameFilter) for f in socketcand_log.filters):
        socketcand_log.addFilter(_SplitFrameFilter())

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
    """Master-side state of one drive: its node, its newest reports and the set-point handshake.

    ``lock`` guards the RPDO buffer, the handshake and the newest statusword: the caller's thread sends
    set-points, the receive thread records reports and clears bit 4 on the acknowledge.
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
        self.state: PowerState | None = None
        self.position = 0
        self.received_at: float | None = None  # time.monotonic() when the newest TPDO was read
        self.sampled_at: float | None = None  # its bus timestamp (time.time() clock, corrected)
        self.heartbeat_at: float | None = None  # time.monotonic() when the newest heartbeat was read
        self.nmt_state: int | None = None
        self.heartbeats_since_report = 0  # heartbeats read since its newest TPDO
        self.quick_stop_option: int | None = None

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
        config.validate()
        self._config = config
        self._given_bus = bus
        self._bus: can.BusABC | None = None
        self._network: canopen.Network | None = None
        self._drives: list[_Drive] = []
        self._error_frames = _ErrorFrameCounter()
        # Notified on every TPDO and fault: enable() and check_ready() wait on it.
        self._status = threading.Condition()
        self._faults_lock = threading.Lock()
        self._faults: list[DriveFaultError] = []
        self._fault_listeners: list[FaultListener] = []
        self._connected = False
        self._started = False  # the drives are NMT OPERATIONAL: watch them
        self._enabled = False
        self._enabling = False  # enable() resets faults: a FAULT statusword then is no news
        self._closed = False
        period = config.heartbeat_period_s
        # A report older than this is not fresh (the drives give the master as long).
        self._stale_after_s = max(HEARTBEAT_MARGIN * period, 5 * config.sync_period_s)
        self._consumer_time_s = HEARTBEAT_MARGIN * period  # both ways
        self._watch_stop = threading.Event()
        self._sync_on = False  # the watch thread sends SYNC (once the drives are configured)
        self._watch_thread: threading.Thread | None = None
        self._realtime_threads: set[int] = set()
        # Bus timestamps → time.time(): 0 when the interface stamps frames with the wall clock.
        self._clock_offset: float | None = None
        # Reports sampled before this (time.time()) are history: the master was frozen since.
        self._valid_after = float("-inf")
        self._stall_gap_s = 0.0  # the last heartbeat gap longer than the drives' consumer time
        # After this thread or the process was frozen: judge no drive before the receive thread has read
        # a frame stamped (time.time() clock) at or after ``_judge_from``, or until ``_judge_by``.
        self._judge_from: float | None = None
        self._judge_by = 0.0
        self._read_up_to = float("-inf")  # bus time of the newest frame the receive thread has handled
        self._stall_pending = False
        self.heartbeat_gap_max_s = 0.0  # longest interval between two of our heartbeats since connect
        # Called (in the watch thread) with every interval between two of our heartbeats, seconds.
        self.heartbeat_observer: Callable[[float], None] | None = None
        self.heartbeats_sent = 0
        self.stalls = 0  # heartbeat gaps longer than the drives' consumer time

    # -- lifecycle ---------------------------------------------------------------------------------

    def connect(self) -> None:
        """Open the bus, start the heartbeat, configure every drive over SDO, start SYNC, NMT-start them.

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

        A drive in FAULT gets a fault reset (the operator's reset); one in QUICK STOP ACTIVE is switched
        off first and enabled from there. Raises ``DriveFaultError`` (a drive stays in FAULT),
        ``DriveNotRespondingError`` (a drive stopped reporting), ``MotorError`` (a drive does not follow
        the state machine within ``connect_timeout_s``), ``MotorBusClosedError``.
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
        self._stall_pending = False
        for drive in self._drives:
            with drive.lock:
                # Never let an old target through: the drives hold their actual position when enabled.
                drive.target = drive.position
                drive.awaiting_ack = False
        started = time.monotonic()
        # A statusword from before enable() may predate a fault or quick stop whose EMCY is here
        # already: judge every drive by a report of its own taken after we began.
        since = time.time()
        deadline = started + self._config.connect_timeout_s
        last_sent: dict[int, tuple[PowerState, float]] = {}
        while True:
            now = time.monotonic()
            pending = [d for d in self._drives if not self._sampled_since(d, since) or d.state is not OE]
            if not pending:
                break
            if now > deadline:
                raise self._enable_failure(pending)
            for drive in pending:
                state = drive.state
                if not self._sampled_since(drive, since) or state is None:
                    continue
                controlword = _TOWARDS_ENABLED.get(state)
                sent = last_sent.get(drive.spec.node_id)
                # Resend only when the state moved, or when the drive ignored us for a few SYNCs.
                if controlword is None or (
                    sent is not None and sent[0] is state and now - sent[1] < 3 * self._config.sync_period_s
                ):
                    continue
                with _translate(f"switching its CiA 402 state from {state.label}", drive.spec), drive.lock:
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
        self._started = False  # what the drives report from here on is our own doing
        network = self._network
        if network is not None and self._connected:
            try:
                for drive in self._drives:
                    # Only drives under our control; QUICK STOP ACTIVE and FAULT are left as they are.
                    with drive.lock:
                        if drive.state in (OE, PowerState.SWITCHED_ON):
                            drive.awaiting_ack = False
                            drive.transmit(CW_SHUTDOWN, drive.target)
                self._wait_until(lambda: all(d.state is not OE for d in self._drives), 0.1)
                self._sync_on = False
                for drive in self._drives:
                    drive.node.nmt.state = "PRE-OPERATIONAL"
            except Exception as exc:  # a dying bus must not stop the rest of the cleanup
                log.warning("CAN: clean shutdown of the drives failed: %s", exc)
        self._teardown()

    def crash(self) -> None:
        """For tests: die like a killed process. Heartbeat, SYNC and all traffic stop at once; no NMT,
        no controlword, nothing sent. The drives' own watchdog must stop them. Never raises."""
        self._closed = True
        self._started = False
        self._teardown()

    # -- commands ----------------------------------------------------------------------------------

    def check_ready(self, wait_s: float | None = None) -> None:
        """See ``MotorBus.check_ready``; ``wait_s`` None waits up to ``3 × heartbeat_period_s``."""
        deadline = time.monotonic() + (self._stale_after_s if wait_s is None else wait_s)
        while True:
            try:
                self._require_ready()
                return
            except DriveNotRespondingError:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise
            with self._status:
                self._status.wait(timeout=min(remaining, self._config.sync_period_s))

    def send_setpoint(self, joints: Joints) -> None:
        """Send ``joints`` to every drive now (four RPDO frames); never waits for the drives.

        Only when every drive's newest fresh statusword says OPERATION ENABLED (``check_ready``); the
        state is checked again under each drive's lock just before its frame. Each frame sets
        controlword bit 4 (new set-point) and bit 5 (change set immediately); bit 4 is cleared from the
        receive thread when the drive acknowledges (statusword bit 12). If a drive has not acknowledged
        the previous set-point yet, bit 4 is dropped and raised again in two back-to-back frames so that
        the newer target is a fresh rising edge. Raises what ``check_ready()`` raises (nothing is sent
        then), ``MotorError`` (CAN failure), ``MotorBusClosedError``; ``ValueError`` for angles that are
        not finite or beyond the drives' 32-bit position range.
        """
        self._require_ready()
        counts = joints_to_counts(joints, self._config.drives)  # ValueError for NaN
        if any(not -(2**31) <= c < 2**31 for c in counts.values()):
            raise ValueError(f"{joints} is beyond the drives' position range (32-bit encoder counts)")
        command = CW_ENABLE_OPERATION | CW_CHANGE_IMMEDIATELY | CW_NEW_SETPOINT
        for drive in self._drives:
            with _translate("sending a set-point", drive.spec), drive.lock:
                if drive.state is not OE:  # it changed since the check: not one frame more
                    raise self._state_fault(drive)
                if drive.controlword & CW_NEW_SETPOINT:
                    drive.transmit(drive.controlword & ~CW_NEW_SETPOINT, drive.target)
                drive.transmit(command, counts[drive.spec.node_id])
                drive.awaiting_ack = True

    def hold(self) -> None:
        """Halt every drive where it is (controlword bit 8), staying enabled; the next
        ``send_setpoint`` releases the halt. No effect while not enabled. A drive that is not fresh and
        OPERATION ENABLED gets nothing (the halt carries "enable operation"); the others are halted and
        then the first such drive's problem is raised (``DriveFaultError``, ``DriveNotRespondingError``).
        Raises ``MotorError`` (CAN failure), ``MotorBusClosedError``."""
        self._require_connected()
        if not self._enabled:
            return
        now, wall = time.monotonic(), time.time()
        skipped: list[_Drive] = []
        for drive in self._drives:
            with _translate("halting", drive.spec), drive.lock:
                if not self._fresh(drive, now, wall) or drive.state is not OE:
                    skipped.append(drive)
                    continue
                drive.transmit(drive.controlword | CW_HALT, drive.target)
        if skipped:
            drive = skipped[0]
            if not self._fresh(drive, now, wall):
                raise self._stale([drive])
            raise self._state_fault(drive)

    def quick_stop(self) -> None:
        """Send the CiA 402 quick stop command to every drive now; returns without waiting.

        The drives stop on their quick-stop ramp and then do what 0x605A says (2: switch off; 5–8: stay
        in QUICK STOP ACTIVE, holding); ``enable()`` resumes. Safe in every state, so it goes to every
        drive whatever it last reported. Raises ``MotorError`` (CAN failure; every drive is still tried),
        ``MotorBusClosedError``.
        """
        self._require_connected()
        self._enabled = False
        failure: MotorError | None = None
        for drive in self._drives:
            try:
                with _translate("quick-stopping", drive.spec), drive.lock:
                    drive.awaiting_ack = False
                    drive.transmit(CW_QUICK_STOP, drive.target)
            except MotorError as exc:
                failure = failure or exc
        if failure is not None:
            raise failure

    # -- state -------------------------------------------------------------------------------------

    def actual_joints(self) -> Joints:
        """Joint angles from the drives' newest TPDOs (at most one SYNC period old).

        Raises ``DriveNotRespondingError`` (a drive's reports are not fresh: the position is unknown),
        ``MotorError`` (not connected), ``MotorBusClosedError``.
        """
        self._require_connected()
        now, wall = time.monotonic(), time.time()
        stale = [d for d in self._drives if not self._fresh(d, now, wall)]
        if stale:
            raise self._stale(stale)
        return counts_to_joints({d.spec.node_id: d.position for d in self._drives}, self._config.drives)

    def drive_states(self) -> dict[int, str]:
        """CiA 402 state of every drive by node id, from its newest statusword (``"UNKNOWN"`` before)."""
        return {d.spec.node_id: "UNKNOWN" if d.state is None else d.state.label for d in self._drives}

    def drive_status(self) -> tuple[DriveStatus, ...]:
        now, wall = time.monotonic(), time.time()
        statuses = []
        for d in self._drives:
            fresh = self._connected and self._fresh(d, now, wall)
            statuses.append(
                DriveStatus(
                    node_id=d.spec.node_id,
                    label=d.spec.label,
                    state=d.state if fresh else None,
                    position_counts=d.position if fresh else None,
                    heartbeat_age_s=None if d.heartbeat_at is None else now - d.heartbeat_at,
                    nmt_state=None if d.nmt_state is None else NMT_STATES.get(d.nmt_state, f"0x{d.nmt_state:02X}"),
                    quick_stop_option=d.quick_stop_option,
                )
            )
        return tuple(statuses)

    @property
    def faults(self) -> tuple[DriveFaultError, ...]:
        with self._faults_lock:
            return tuple(self._faults)

    @property
    def can_error_frames(self) -> int:
        """CAN error frames seen on the bus since ``connect()``."""
        return self._error_frames.count

    @property
    def fresh_within_s(self) -> float:
        """How old a report may be and still count as fresh (three heartbeat periods, ≥ five SYNCs)."""
        return self._stale_after_s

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
            node.nmt.add_heartbeat_callback(functools.partial(self._on_heartbeat, drive))
            drive.tpdo.add_callback(functools.partial(self._on_tpdo, drive))
            self._drives.append(drive)
        # The master's heartbeat is on the bus before any drive is told to watch it.
        self._watch_stop.clear()
        self._watch_thread = threading.Thread(target=self._watch, name="canopen-watch", daemon=True)
        self._watch_thread.start()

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
        consumer_ms = round(self._consumer_time_s * 1000)
        self._write(drive, 0x1017, heartbeat_ms)
        # The safety pair, action first: what to do (quick stop, then 0x605A), then arm the watchdog.
        self._write(drive, 0x6007, ABORT_CONNECTION_QUICK_STOP)
        self._write(drive, 0x605A, config.quick_stop_option)
        with _translate("reading back its quick stop option code (0x605A)", spec):
            drive.quick_stop_option = int(sdo[0x605A].raw)
        if drive.quick_stop_option != config.quick_stop_option:
            raise MotorError(
                f"{spec.label} keeps quick stop option code {drive.quick_stop_option} after being set to "
                f"{config.quick_stop_option}: check the drive's configuration"
            )
        if quick_stop_stays_active(drive.quick_stop_option):
            log.warning(
                "CAN: %s stays in QUICK STOP ACTIVE after a quick stop (0x605A = %d), where 'enable operation' "
                "re-enables it: the master sends it nothing but a quick stop until an operator's enable",
                spec.label,
                drive.quick_stop_option,
            )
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
        self._sync_on = True  # the watch thread sends it
        with _translate("starting NMT"):
            for drive in self._drives:
                drive.node.nmt.state = "OPERATIONAL"
        since = time.time()
        if not self._wait_until(
            lambda: all(self._sampled_since(d, since) and d.nmt_state == NMT_OPERATIONAL for d in self._drives),
            self._config.connect_timeout_s,
        ):
            silent = [d.spec.label for d in self._drives if not self._sampled_since(d, since)]
            if silent:
                raise DriveNotRespondingError(silent, "sent no position (TPDO1) after NMT start")
            quiet = [d.spec.label for d in self._drives if d.nmt_state != NMT_OPERATIONAL]
            raise DriveNotRespondingError(quiet, "sent no heartbeat in NMT OPERATIONAL after NMT start")
        self._started = True

    def _teardown(self) -> None:
        """Stop everything of ours on the bus, abruptly. Never raises."""
        self._enabled = False
        self._connected = False
        self._started = False
        self._watch_stop.set()
        watch, self._watch_thread = self._watch_thread, None
        if watch is not None and watch is not threading.current_thread():
            watch.join(timeout=2.0)
        network, self._network = self._network, None
        if network is not None and network.notifier is not None:
            with contextlib.suppress(Exception):
                network.notifier.stop(timeout=2 * _NOTIFIER_CYCLE_S + 0.5)
        bus, self._bus = self._bus, None
        if bus is not None and bus is not self._given_bus:
            with contextlib.suppress(Exception):
                bus.shutdown()

    # -- the watch thread: our heartbeat, theirs, and the freshness of everything ---------------------

    def _watch(self) -> None:
        """The master's clock: SYNC and its heartbeat, from one real-time thread of this process (a
        kernel timer would go on beating for a frozen process), and every deadline of the drives."""
        make_current_thread_realtime(self._config.realtime_priority, "the CANopen master's heartbeat thread")
        heartbeat_period, sync_period = self._config.heartbeat_period_s, self._config.sync_period_s
        heartbeat = bytes([NMT_OPERATIONAL])
        next_beat = next_sync = planned = time.monotonic()
        last_beat: float | None = None
        failed = False
        while not self._watch_stop.is_set():
            now = time.monotonic()
            if now - planned > sync_period:
                # This thread (the process, the host) was frozen: frames that came meanwhile may still be
                # unread. Judge nobody before the receive thread has read up to now.
                self._defer_judgement(now)
            network = self._network
            try:
                if now >= next_beat and network is not None:
                    network.send_message(0x700 + self._config.master_node_id, heartbeat)
                if now >= next_sync and self._sync_on and network is not None:
                    network.sync.transmit()
                failed = False
            except Exception as exc:  # a bus that broke under us: the drives stop, and so do we
                if not failed:
                    self._master_fault(f"the edge cannot send SYNC and its heartbeat ({exc}): check the CAN adapter")
                failed = True
            if now >= next_beat:
                if last_beat is not None:
                    self._heartbeat_sent(now - last_beat)
                self.heartbeats_sent += 1
                last_beat = now
                next_beat = _next_tick(next_beat, heartbeat_period, now)
            if now >= next_sync:
                next_sync = _next_tick(next_sync, sync_period, now)
            if self._started:
                try:
                    self._check_drives(now)
                except Exception:  # the heartbeat goes on; the cart does not
                    log.exception("CAN: checking the drives failed")
                    self._master_fault("the edge's CAN watch failed: see the edge agent's log, then restart it")
            wake = min(next_beat, next_sync if self._sync_on else next_beat, self._next_expiry(now))
            planned = max(wake, time.monotonic() + 0.0002)
            self._watch_stop.wait(planned - time.monotonic())

    def _heartbeat_sent(self, gap: float) -> None:
        self.heartbeat_gap_max_s = max(self.heartbeat_gap_max_s, gap)
        if self.heartbeat_observer is not None:
            self.heartbeat_observer(gap)
        if gap <= self._consumer_time_s or not self._started:
            return
        # The drives went without our heartbeat for longer than they allow: they have quick-stopped.
        # What arrives now is the backlog of that time; read it before judging anyone.
        self.stalls += 1
        self._valid_after = time.time()
        self._stall_gap_s = gap
        self._defer_judgement(time.monotonic())
        self._stall_pending = True
        log.error(
            "CAN: the edge's heartbeat stopped for %.0f ms (the drives allow %.0f ms; the edge was frozen or "
            "starved): the drives have quick-stopped on it",
            gap * 1000,
            self._consumer_time_s * 1000,
        )
        with self._status:
            self._status.notify_all()

    def _next_expiry(self, now: float) -> float:
        """The next moment a heartbeat or a report of some drive expires (at most one period ahead)."""
        expiry = now + self._config.heartbeat_period_s
        for drive in self._drives:
            for seen, allowed in (
                (drive.heartbeat_at, self._consumer_time_s),
                (drive.received_at, self._stale_after_s),
            ):
                if seen is not None and seen + allowed > now:
                    expiry = min(expiry, seen + allowed)
        if self._judge_from is not None:
            expiry = min(expiry, now + self._config.sync_period_s)
        return expiry

    def _defer_judgement(self, now: float) -> None:
        self._judge_from = time.time()
        self._judge_by = now + self._stale_after_s

    def _judging(self, now: float) -> bool:
        """False while the backlog of a freeze is still being read (see ``_judge_from``); after a stall of
        our heartbeat, also until every drive has reported again (its word is the cause to latch)."""
        if self._judge_from is None:
            return True
        if now < self._judge_by:
            if self._read_up_to < self._judge_from:
                return False
            if self._stall_pending and not all(self._sampled_since(d, self._valid_after) for d in self._drives):
                return False
        self._judge_from = None
        return True

    def _check_drives(self, now: float) -> None:
        """Latch what the drives' silence says (watch thread)."""
        if not self._judging(now):
            return
        faulted = {f.node_id for f in self.faults}
        for drive in self._drives:
            if drive.spec.node_id in faulted:
                continue
            label = drive.spec.label
            heard = drive.heartbeat_at
            if heard is None or now - heard > self._consumer_time_s:
                missing = "no heartbeat yet" if heard is None else f"no heartbeat for {(now - heard) * 1000:.0f} ms"
                self._record_fault(
                    DriveFaultError(
                        f"{label} is silent ({missing}; it may miss {self._consumer_time_s * 1000:.0f} ms"
                        f"{self._stall_note()}): check its power and CAN wiring, then reset",
                        node_id=drive.spec.node_id,
                        kind=DriveFaultKind.HEARTBEAT,
                    )
                )
                continue
            reported = drive.received_at
            # Two heartbeats or more since its newest statusword: alive, but not reporting. (One may have
            # been on its way when a drive fell silent; a silent drive is its heartbeat's verdict above.)
            alive = drive.heartbeats_since_report >= 2
            if self._enabled and alive and (reported is None or now - reported > self._stale_after_s):
                self._record_fault(
                    DriveFaultError(
                        f"{label} sends heartbeats but no status or position (TPDO1) for over "
                        f"{self._stale_after_s * 1000:.0f} ms: check SYNC and its PDO configuration, then reset",
                        node_id=drive.spec.node_id,
                        kind=DriveFaultKind.NO_STATUS,
                    )
                )
        if self._stall_pending:
            self._stall_pending = False
            if not self.faults:
                self._master_fault(
                    f"the edge's CAN heartbeat stopped for {self._stall_gap_s * 1000:.0f} ms, longer than the "
                    f"drives' {self._consumer_time_s * 1000:.0f} ms, yet no drive reported a stop: check the "
                    "edge's CPU load and the drives' heartbeat consumer (0x1016) and abort option (0x6007)"
                )

    def _stall_note(self) -> str:
        if self._stall_gap_s <= 0:
            return ""
        return f", after the edge's heartbeat stopped for {self._stall_gap_s * 1000:.0f} ms"

    def _master_fault(self, message: str) -> None:
        if any(f.node_id is None for f in self.faults):
            return  # the first of the master's own faults stays
        self._record_fault(DriveFaultError(message, node_id=None, kind=DriveFaultKind.MASTER))

    # -- receive thread ----------------------------------------------------------------------------

    def _realtime_receive(self) -> None:
        ident = threading.get_ident()
        if ident not in self._realtime_threads:
            self._realtime_threads.add(ident)
            make_current_thread_realtime(self._config.realtime_priority, "the CANopen master's receive thread")

    def _bus_time(self, stamp: float) -> float:
        """A frame's bus timestamp on the time.time() clock."""
        if self._clock_offset is None:
            offset = time.time() - stamp
            # Interfaces that stamp with the wall clock need no correction; others get one, measured here.
            self._clock_offset = 0.0 if abs(offset) < 1.0 else offset
        return stamp + self._clock_offset

    def _on_tpdo(self, drive: _Drive, pdo_map: PdoMap) -> None:
        self._realtime_receive()
        statusword = int(pdo_map[0x6041].raw)
        state = PowerState.from_statusword(statusword)
        stamp = pdo_map.timestamp
        with drive.lock:
            drive.statusword = statusword
            drive.state = state
            drive.position = int(pdo_map[0x6064].raw)
            drive.received_at = time.monotonic()
            drive.sampled_at = self._bus_time(stamp) if stamp is not None else time.time()
            self._read_up_to = max(self._read_up_to, drive.sampled_at)
            drive.heartbeats_since_report = 0
            if drive.awaiting_ack and statusword & SW_SETPOINT_ACK:
                drive.awaiting_ack = False
                if state is OE:  # clearing bit 4 carries "enable operation" too
                    drive.transmit(drive.controlword & ~CW_NEW_SETPOINT, drive.target)
        self._watch_state(drive, state)
        with self._status:
            self._status.notify_all()

    def _watch_state(self, drive: _Drive, state: PowerState) -> None:
        """A drive that is not OPERATION ENABLED while enabled, or in FAULT at all, latches a fault."""
        if self._enabling or not self._started or state is OE:
            return
        if not state.is_fault and not self._enabled:
            return
        if any(f.node_id == drive.spec.node_id for f in self.faults):
            return  # the first cause stays (an EMCY usually comes first; the statusword when it got lost)
        self._record_fault(DriveFaultError.from_state(drive.spec, state, self._stall_note()))

    def _on_heartbeat(self, drive: _Drive, nmt_state: int) -> None:
        self._realtime_receive()
        drive.heartbeat_at = time.monotonic()
        drive.nmt_state = nmt_state
        drive.heartbeats_since_report += 1
        stamp = drive.node.nmt.timestamp
        self._read_up_to = max(self._read_up_to, self._bus_time(stamp) if stamp is not None else time.time())
        if not self._started or nmt_state == NMT_OPERATIONAL:
            return
        if any(f.node_id == drive.spec.node_id for f in self.faults):
            return
        if nmt_state == NMT_BOOT_UP:
            what = "rebooted (boot-up message: a power loss or a reset) and lost its configuration"
            check = "check its power, then restart the edge agent"
        else:
            what = f"left NMT OPERATIONAL (now {NMT_STATES.get(nmt_state, hex(nmt_state))}): its PDOs are off"
            check = "check who sends NMT commands on the bus, then reset"
        self._record_fault(
            DriveFaultError(f"{drive.spec.label} {what}: {check}", node_id=drive.spec.node_id, kind=DriveFaultKind.NMT)
        )

    def _on_emcy(self, drive: _Drive, emcy: EmcyError) -> None:
        self._realtime_receive()
        if emcy.code & 0xFF00 == 0:  # "error reset / no error": news for the log, not a reset of ours
            log.info("CAN: %s reports no error any more", drive.spec.label)
            return
        self._record_fault(DriveFaultError.from_emcy(drive.spec, emcy, self._stall_note()))

    def _record_fault(self, fault: DriveFaultError) -> None:
        log.error("CAN: %s", fault)
        with self._faults_lock:
            self._faults.append(fault)
        for listener in list(self._fault_listeners):
            try:
                listener(fault)
            except Exception:  # one broken listener must not hide the fault from the others
                log.exception("fault listener %r failed", listener)
        with self._status:
            self._status.notify_all()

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

    def _require_ready(self) -> None:
        self._require_connected()
        faults = self.faults
        if faults:
            raise faults[0].with_traceback(None)
        if not self._enabled:
            raise MotorError("the drives are not enabled: call enable() (after a quick stop, that is the reset)")
        now, wall = time.monotonic(), time.time()
        stale = [d for d in self._drives if not self._fresh(d, now, wall)]
        if stale:
            raise self._stale(stale)
        for drive in self._drives:
            if drive.state is not OE:
                raise self._state_fault(drive)

    def _state_fault(self, drive: _Drive) -> DriveFaultError:
        """The fault for a drive that is not OPERATION ENABLED where it must be; latched, unless one is."""
        for fault in self.faults:
            if fault.node_id == drive.spec.node_id:
                return fault
        state = drive.state or PowerState.NOT_READY_TO_SWITCH_ON
        fault = DriveFaultError.from_state(drive.spec, state, self._stall_note())
        self._record_fault(fault)
        return fault

    def _stale(self, drives: Sequence[_Drive]) -> DriveNotRespondingError:
        return DriveNotRespondingError(
            [d.spec.label for d in drives], f"reported no fresh status for over {self._stale_after_s * 1000:.0f} ms"
        )

    def _fresh(self, drive: _Drive, now: float, wall: float) -> bool:
        """The drive's newest report is fresh by the receive thread's clock and by its bus timestamp,
        was sampled after the master's last stall (module docstring), and its heartbeat is not overdue
        (a drive found silent has no known position, however recent its last report)."""
        received, sampled, heard = drive.received_at, drive.sampled_at, drive.heartbeat_at
        return (
            received is not None
            and sampled is not None
            and heard is not None
            and now - received <= self._stale_after_s
            and wall - sampled <= self._stale_after_s
            and now - heard <= self._consumer_time_s
            and sampled >= self._valid_after
        )

    def _sampled_since(self, drive: _Drive, since: float) -> bool:
        return drive.sampled_at is not None and drive.sampled_at > since and drive.sampled_at >= self._valid_after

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
        faulted = [d for d in pending if d.state is not None and d.state.is_fault]
        if faulted:
            drive = faulted[0]
            return DriveFaultError(
                f"{drive.spec.label} stays in FAULT after a fault reset: "
                "read the drive's error history (0x1003) and clear the cause",
                node_id=drive.spec.node_id,
                kind=DriveFaultKind.STATE,
                state=drive.state,
            )
        now, wall = time.monotonic(), time.time()
        stale = [d for d in pending if not self._fresh(d, now, wall)]
        if stale:
            return self._stale(stale)
        stuck = ", ".join(f"{d.spec.label} in {d.state.label if d.state else 'UNKNOWN'}" for d in pending)
        return MotorError(
            f"drives did not reach OPERATION ENABLED ({stuck}): check the power stage supply "
            "and the drives' enable / safe torque off inputs"
        )
