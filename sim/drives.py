"""Simulated CiA 402 drives: the cart's four motors as CANopen slaves on a python-can bus.

They are the fake the tests use instead of mocks. The edge's CANopen master talks to them over CAN as
it talks to real drives (SDO configuration, NMT, PDOs on SYNC, heartbeats, EMCY), and the simulated
phantom reads the endoscope's pose from their actual positions: nothing reaches the simulated tip
except through CAN.

Each ``SimulatedDrive`` is a ``canopen.LocalNode`` with an object dictionary built here, and adds what
``LocalNode`` leaves to the application:

- the whole CiA 402 power state machine (``edge_agent.cia402.PowerState``): NOT READY TO SWITCH ON while
  booting, SWITCH ON DISABLED, READY TO SWITCH ON, SWITCHED ON, OPERATION ENABLED, QUICK STOP ACTIVE,
  FAULT REACTION ACTIVE (for ``fault_reaction_s``) and FAULT, driven by the controlword 0x6040 and
  reported in the statusword 0x6041. A quick stop follows the quick stop option code 0x605A: 0 switches
  off at once; 1–4 hold QUICK STOP ACTIVE for ``quick_stop_ramp_s`` and then go on to SWITCH ON
  DISABLED; 5–8 stay in QUICK STOP ACTIVE, where "enable operation" (0x000F) re-enables the drive
  (transition 16), exactly the trap a master must not walk into;
- profile position mode (0x6060 = 1): a rising edge of controlword bit 4 takes the target 0x607A
  (bit 5 change set immediately, bit 6 relative, bit 8 halt) and sets statusword bit 12 until bit 4
  falls; the position moves towards the target at the profile velocity 0x6081 (``step()``, 1 kHz); the
  simulated motor stops at once on a quick stop or a fault;
- PDOs as the master configures them over SDO (0x1400/0x1600 receive, 0x1800/0x1A00 transmit),
  active in NMT OPERATIONAL; transmit PDOs of types 1–240 go out on SYNC;
- its own heartbeat (0x1017), sent from the firmware loop (``step()``) like a drive's timer, and a
  consumer of the master's (0x1016): when the master has been silent for longer than the consumer time,
  EMCY 0x8130 and the abort connection option 0x6007 (3 = quick stop, as 0x605A says);
- what happens at the drive's own side, for the tests: ``stop_input()`` (its quick stop input: no
  EMCY), ``safe_torque_off()`` (power stage off: SWITCH ON DISABLED, no EMCY), ``inject_fault(code)``
  (EMCY unless told not to, FAULT REACTION ACTIVE, then FAULT), ``reboot()`` (power cycle: back to its
  factory settings, boot-up message), ``force_state(state)`` (another master or a vendor tool put it
  there), ``disconnect()`` / ``reconnect()`` (its cable: it runs on, and its watchdog trips) and
  ``silence()`` (no power: the node answers nothing any more).

Every power state a drive passes through is kept in ``state_log`` and every controlword it receives in
``controlword_log`` (with the state it arrived in), so a test can prove what the master did and did not do.

``SimulatedCart`` puts the drives of a ``CanConfig`` on one bus (python-can's ``virtual`` bus named
``config.channel`` unless given another) and runs their firmware loop in one 1 kHz thread (SCHED_FIFO
where permitted: the drives stand in for firmware, and their watchdog must not trip because a loaded
test process starved it). Other processes reach that bus through ``sim.can_gateway``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from types import TracebackType

import can
import canopen
from canopen import objectdictionary as od
from canopen.nmt import NMT_STATES
from canopen.sdo import SdoAbortedError

from edge_agent.cia402 import (
    CW_CHANGE_IMMEDIATELY,
    CW_COMMAND_MASK,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_HALT,
    CW_NEW_SETPOINT,
    CW_RELATIVE,
    CW_SWITCH_ON,
    PROFILE_POSITION,
    SW_REMOTE,
    SW_SETPOINT_ACK,
    SW_TARGET_REACHED,
    SW_VOLTAGE_ENABLED,
    PowerState,
    od_record,
    od_variable,
    quick_stop_stays_active,
)
from edge_agent.config import CanConfig
from services.cart import DriveSpec, counts_to_joints
from services.domain import Joints
from services.realtime import make_current_thread_realtime

__all__ = [
    "DEFAULT_PROFILE_VELOCITY",
    "EMCY_HEARTBEAT_LOST",
    "EMCY_OVERCURRENT",
    "ControlwordRecord",
    "PowerState",
    "SetpointRecord",
    "SimulatedCart",
    "SimulatedDrive",
    "drive_object_dictionary",
]

log = logging.getLogger(__name__)

DEVICE_TYPE_CIA402_SERVO = 0x00020192
# A geared DC motor's encoder: fast enough that one step of the edge loop (≤ 0.5 rad, ~1300 counts)
# completes in ~26 ms, as DESIGN's 2 Hz loop expects.
DEFAULT_PROFILE_VELOCITY = 50_000  # counts/s
EMCY_HEARTBEAT_LOST = 0x8130  # CiA 301: life guard error or heartbeat error
EMCY_OVERCURRENT = 0x2310  # CiA 402: continuous over-current
# Out of the box (0x6007 = 1: fault on a lost master, 0x605A = 2: ramp, then switch off).
FACTORY_ABORT_CONNECTION_OPTION = 1
FACTORY_QUICK_STOP_OPTION = 2
# Priority of the firmware loop and the receive thread under SCHED_FIFO (above the master's 20: the
# drives are firmware, they must never be the late party).
SIM_REALTIME_PRIORITY = 30
_NMT_CODES = {name: code for code, name in NMT_STATES.items()}
# A firmware loop that wakes this late was frozen itself (the host, not the master): see postpone_watchdog.
_FROZEN_AFTER_S = 0.005

_POWERED = {
    PowerState.READY_TO_SWITCH_ON,
    PowerState.SWITCHED_ON,
    PowerState.OPERATION_ENABLED,
    PowerState.QUICK_STOP_ACTIVE,
}


@dataclass(frozen=True, slots=True)
class SetpointRecord:
    """A set-point a drive accepted (rising edge of controlword bit 4)."""

    received_mono: float  # time.monotonic() when the drive took it
    node_id: int
    target_counts: int
    frame_timestamp: float | None  # the CAN frame's bus timestamp (time.time() on virtual); None via SDO


@dataclass(frozen=True, slots=True)
class ControlwordRecord:
    """A controlword a drive received, and the power state it was in when it did."""

    received_mono: float
    controlword: int
    state: PowerState


@dataclass(frozen=True, slots=True)
class _Pdo:
    cob_id: int
    transmission_type: int
    entries: tuple[tuple[int, int, int], ...]  # (index, subindex, bits) in frame order


def _mapping_entry(index: int, bits: int, subindex: int = 0) -> int:
    return index << 16 | subindex << 8 | bits


def drive_object_dictionary(node_id: int, profile_velocity: int = DEFAULT_PROFILE_VELOCITY) -> od.ObjectDictionary:
    """The simulated drive's object dictionary, as a vendor's EDS would describe it.

    Defaults follow a typical drive out of the box: RPDO1 / TPDO1 mapped and enabled (TPDO1
    event-driven), PDOs 2–4 disabled, no heartbeat, no heartbeat consumer, no operation mode.
    """
    d = od.ObjectDictionary()
    for obj in (
        od_variable(0x1000, 0, "Device type", od.UNSIGNED32, "ro", DEVICE_TYPE_CIA402_SERVO),
        od_variable(0x1001, 0, "Error register", od.UNSIGNED8, "ro", 0),
        od_record(0x1016, "Consumer heartbeat time", [od_variable(0x1016, 1, "Consumer 1", od.UNSIGNED32, "rw", 0)]),
        od_variable(0x1017, 0, "Producer heartbeat time", od.UNSIGNED16, "rw", 0),
        od_record(
            0x1018,
            "Identity object",
            [
                od_variable(0x1018, 1, "Vendor-ID", od.UNSIGNED32, "ro", 0),
                od_variable(0x1018, 2, "Product code", od.UNSIGNED32, "ro", 0x0B11),
                od_variable(0x1018, 3, "Revision number", od.UNSIGNED32, "ro", 1),
                od_variable(0x1018, 4, "Serial number", od.UNSIGNED32, "ro", node_id),
            ],
        ),
        od_variable(0x603F, 0, "Error code", od.UNSIGNED16, "ro", 0),
        od_variable(0x6007, 0, "Abort connection option code", od.INTEGER16, "rw", 1),
        od_variable(0x6040, 0, "Controlword", od.UNSIGNED16, "rw", 0),
        od_variable(0x6041, 0, "Statusword", od.UNSIGNED16, "ro"),
        od_variable(0x605A, 0, "Quick stop option code", od.INTEGER16, "rw", 2),
        od_variable(0x6060, 0, "Modes of operation", od.INTEGER8, "rw", 0),
        od_variable(0x6061, 0, "Modes of operation display", od.INTEGER8, "ro"),
        od_variable(0x6064, 0, "Position actual value", od.INTEGER32, "ro"),
        od_variable(0x607A, 0, "Target position", od.INTEGER32, "rw", 0),
        od_variable(0x6081, 0, "Profile velocity", od.UNSIGNED32, "rw", profile_velocity),
        od_variable(0x6502, 0, "Supported drive modes", od.UNSIGNED32, "ro", 0x0001),
    ):
        d.add_object(obj)
    defaults = {
        0x1600: [_mapping_entry(0x6040, 16), _mapping_entry(0x607A, 32)],
        0x1A00: [_mapping_entry(0x6041, 16), _mapping_entry(0x6064, 32)],
    }
    for n in range(4):
        for comm, mapping, base, transmission in (
            (0x1400 + n, 0x1600 + n, 0x200, 255),
            (0x1800 + n, 0x1A00 + n, 0x180, 254),
        ):
            cob_id = base + 0x100 * n + node_id
            d.add_object(
                od_record(
                    comm,
                    f"PDO communication parameter 0x{comm:04X}",
                    [
                        od_variable(comm, 1, "COB-ID", od.UNSIGNED32, "rw", cob_id if n == 0 else cob_id | 1 << 31),
                        od_variable(comm, 2, "Transmission type", od.UNSIGNED8, "rw", transmission),
                        od_variable(comm, 3, "Inhibit time", od.UNSIGNED16, "rw", 0),
                        od_variable(comm, 5, "Event timer", od.UNSIGNED16, "rw", 0),
                    ],
                )
            )
            entries = defaults.get(mapping, [])
            record = od_record(
                mapping,
                f"PDO mapping parameter 0x{mapping:04X}",
                [
                    od_variable(
                        mapping,
                        i,
                        f"Mapped object {i}",
                        od.UNSIGNED32,
                        "rw",
                        entries[i - 1] if i <= len(entries) else 0,
                    )
                    for i in range(1, 9)
                ],
                sub0_access="rw",
            )
            record[0].default = len(entries)
            d.add_object(record)
    return d


_receive_thread = threading.local()


def _elevate_receive_thread(priority: int) -> None:
    """Once per receive thread: run it under SCHED_FIFO (the drives' CAN controller answers at once)."""
    if not getattr(_receive_thread, "elevated", False):
        _receive_thread.elevated = True
        make_current_thread_realtime(priority, "the simulated drives' CAN receive thread")


def _error_register(code: int) -> int:
    """CiA 301 error register (0x1001) for an EMCY code: generic bit plus the error's class."""
    by_class = {0x2: 0x02, 0x3: 0x04, 0x4: 0x08, 0x8: 0x10}
    return 0x01 | by_class.get(code >> 12, 0)


class SimulatedDrive:
    """One CiA 402 drive in profile position mode (see the module docstring).

    Thread safety: the CAN receive thread (SDO, NMT, PDOs, SYNC, heartbeats) and the cart's firmware
    loop (``step``) share the drive's state under one lock; frames are sent outside it.
    """

    def __init__(
        self,
        spec: DriveSpec,
        position_counts: int = 0,
        profile_velocity: int = DEFAULT_PROFILE_VELOCITY,
        *,
        quick_stop_ramp_s: float = 0.02,
        fault_reaction_s: float = 0.005,
        boot_s: float = 0.02,
    ) -> None:
        self.spec = spec
        self.node = canopen.LocalNode(spec.node_id, drive_object_dictionary(spec.node_id, profile_velocity))
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        # The heartbeat comes from the firmware loop (step), not from a python-can timer thread of its own.
        nmt = self.node.nmt
        nmt.start_heartbeat = self._start_heartbeat  # type: ignore[method-assign]
        nmt.stop_heartbeat = self._stop_heartbeat  # type: ignore[method-assign]
        nmt.update_heartbeat = lambda: None  # type: ignore[method-assign]
        # How long a quick stop with 0x605A 1–4 stays in QUICK STOP ACTIVE before switching off, how long
        # FAULT REACTION ACTIVE lasts, and how long a reboot takes before the boot-up message.
        self.quick_stop_ramp_s = quick_stop_ramp_s
        self.fault_reaction_s = fault_reaction_s
        self.boot_s = boot_s
        # A drive that ignores writes of 0x605A and keeps this option code (None: it takes what is written).
        self.fixed_quick_stop_option: int | None = None
        # SCHED_FIFO priority of the receive thread that serves this drive (SimulatedCart sets it).
        self.realtime_priority = SIM_REALTIME_PRIORITY
        self.setpoint_log: list[SetpointRecord] = []
        self.controlword_log: list[ControlwordRecord] = []
        self.state_log: list[tuple[float, PowerState]] = []  # (time.monotonic(), state entered)
        self._lock = threading.RLock()
        self._network: canopen.Network | None = None
        self._unplugged: canopen.Network | None = None  # the bus a disconnected drive is cut from
        self._silent = False
        self._state = PowerState.NOT_READY_TO_SWITCH_ON
        self._position = float(position_counts)
        self._default_velocity = float(profile_velocity)
        self._last_step: float | None = None
        self._rx_timestamp: float | None = None
        self._outbox: list[tuple[int, bytes]] = []  # frames the firmware loop sends after its step
        self._factory_settings()
        self.quick_stopped = False
        self.quick_stopped_at: float | None = None  # time.monotonic()
        self.last_heartbeat_at: float | None = None  # time.monotonic() of its newest heartbeat on the bus

    def _factory_settings(self) -> None:
        """What a power-up without saved parameters gives (the object dictionary's defaults)."""
        self.node.data_store.clear()
        self._controlword = 0
        self._mode = 0
        self._target = self._position
        self._pending_target: float | None = None
        self._target_register = 0
        self._velocity = self._default_velocity
        self._setpoint_ack = False
        self._abort_connection_option = FACTORY_ABORT_CONNECTION_OPTION
        self._quick_stop_option = FACTORY_QUICK_STOP_OPTION
        self._error_code = 0
        self._error_register = 0
        # Timed transitions of the firmware loop (time.monotonic(); None: none pending).
        self._switch_off_at: float | None = None  # end of a quick stop with 0x605A 1–4
        self._fault_at: float | None = None  # end of FAULT REACTION ACTIVE
        self._boot_at: float | None = None  # end of a reboot
        # Heartbeat producer (0x1017) and consumer (0x1016:1: whose, how long it may be missing, seen when).
        self._heartbeat_period_s = 0.0
        self._next_heartbeat: float | None = None
        self._consumer_id = 0
        self._consumer_time_s = 0.0
        self._master_seen_at: float | None = None
        self._master_stamp: float | None = None  # bus timestamp of the master's newest heartbeat
        self._master_lost = False
        self._watchdog_after = 0.0  # time.monotonic() before which the watchdog does not judge
        self._pdo_active = False
        self._rpdos: dict[int, _Pdo] = {}
        self._tpdos: list[_Pdo] = []
        self._sync_count = 0

    # -- public state ------------------------------------------------------------------------------

    @property
    def state(self) -> PowerState:
        return self._state

    @property
    def position_counts(self) -> int:
        return round(self._position)

    @property
    def master_heartbeat_seen_at(self) -> float | None:
        """time.monotonic() when the drive last read the master's heartbeat (its watchdog counts from it)."""
        return self._master_seen_at

    @property
    def statusword(self) -> int:
        with self._lock:
            return self._statusword()

    @property
    def nmt_state(self) -> str:
        return self.node.nmt.state

    @property
    def is_silent(self) -> bool:
        return self._silent

    def read(self, index: int, subindex: int = 0) -> int:
        """An integer object's value, as an SDO upload would return it. Raises ``KeyError``."""
        variable = self.node.object_dictionary.get_variable(index, subindex)
        if variable is None:
            raise KeyError(f"no object 0x{index:04X}:{subindex} in {self.spec.label}")
        value = variable.decode_raw(self.node.get_data(index, subindex))
        assert isinstance(value, int)
        return value

    def entered(self, state: PowerState, since: float = float("-inf")) -> list[float]:
        """When (time.monotonic()) the drive entered ``state`` after ``since``."""
        with self._lock:
            return [t for t, s in self.state_log if s is state and t > since]

    # -- lifecycle ---------------------------------------------------------------------------------

    def attach(self, network: canopen.Network) -> None:
        """Join ``network`` (connected) and boot: boot-up message, PRE-OPERATIONAL, SWITCH ON DISABLED."""
        if self._silent:
            return  # a silenced drive never boots
        self._network = network
        network.add_node(self.node)
        network.subscribe(0, self._on_nmt)
        network.subscribe(0x80, self._on_sync)
        self._boot()

    def detach(self) -> None:
        """Leave the bus: heartbeat stopped, nothing received or sent any more."""
        self._stop_heartbeat()
        self._leave()

    def _leave(self) -> canopen.Network | None:
        network, self._network = self._network, None
        if network is not None and self.spec.node_id in network:
            consumer = [0x700 + self._consumer_id] if self._consumer_id else []
            for can_id in (0, 0x80, *self._rpdos, *consumer):
                self._unsubscribe(network, can_id)
            del network[self.spec.node_id]
        return network

    def silence(self) -> None:
        """From now on the drive answers nothing and sends nothing, like one without power."""
        with self._lock:
            self._silent = True
        self.detach()

    def disconnect(self) -> None:
        """Its CAN cable is cut: the drive hears and sends nothing, but runs on, so its own watchdog
        quick-stops it once the master's heartbeat has been missing for the consumer time (no EMCY
        reaches the bus). ``reconnect()`` plugs it back in as it is."""
        with self._lock:
            self._unplugged = self._leave()

    def reconnect(self) -> None:
        """The cable is back: the drive is on the bus again in whatever state its watchdog left it."""
        with self._lock:
            network, self._unplugged = self._unplugged, None
            if network is None:
                return
            self._network = network
            network.add_node(self.node)
            network.subscribe(0, self._on_nmt)
            network.subscribe(0x80, self._on_sync)
            for cob_id in self._rpdos:
                network.subscribe(cob_id, self._on_rpdo)
            if self._consumer_id:
                network.subscribe(0x700 + self._consumer_id, self._on_master_heartbeat)

    # -- what happens at the drive's own side ----------------------------------------------------------

    def stop_input(self) -> None:
        """The drive's own quick stop input fires (a switch, a safety relay): it quick-stops as its
        0x605A says, sends no EMCY, and tells nobody but its statusword. Momentary: nothing holds the
        drive there afterwards, so a master that sends "enable operation" would re-enable it (0x605A
        5–8), which is the case the master must survive."""
        with self._lock:
            if self._state is PowerState.OPERATION_ENABLED:
                self._quick_stop()
            elif self._state in (PowerState.READY_TO_SWITCH_ON, PowerState.SWITCHED_ON):
                self._set_state(PowerState.SWITCH_ON_DISABLED)

    def safe_torque_off(self) -> None:
        """The power stage is cut from outside (safe torque off, the enable input): SWITCH ON DISABLED
        from any powered state, no EMCY."""
        with self._lock:
            if self._state in _POWERED:
                self._halt_motion()
                self._set_state(PowerState.SWITCH_ON_DISABLED)

    def inject_fault(self, code: int = EMCY_OVERCURRENT, *, emcy: bool = True) -> None:
        """Trip as a drive does: motion stops, FAULT REACTION ACTIVE, then FAULT after
        ``fault_reaction_s``; EMCY ``code`` goes out unless ``emcy`` is False (an EMCY lost on the bus)."""
        with self._lock:
            self._enter_fault(code, emcy=emcy)

    def reboot(self) -> None:
        """A power cycle: factory settings (the master's configuration is gone), NOT READY TO SWITCH ON
        for ``boot_s``, then the boot-up message, PRE-OPERATIONAL and SWITCH ON DISABLED."""
        with self._lock:
            self._stop_heartbeat()
            network = self._network
            if network is not None:
                for can_id in (*self._rpdos, *([0x700 + self._consumer_id] if self._consumer_id else [])):
                    self._unsubscribe(network, can_id)
            self._factory_settings()
            self._set_state(PowerState.NOT_READY_TO_SWITCH_ON)
            self._boot_at = time.monotonic() + self.boot_s

    def stop_reporting(self) -> None:
        """Its transmit PDOs stop (a PDO misconfiguration, a broken SYNC input) while its heartbeat goes on."""
        with self._lock:
            self._tpdos = []

    def force_state(self, state: PowerState) -> None:
        """Put the drive in ``state`` as another master or a vendor tool would (no EMCY, no motion)."""
        with self._lock:
            self._halt_motion()
            self._set_state(state)

    # -- the firmware loop (the cart's thread) ----------------------------------------------------------

    def step(self, now: float) -> None:
        """Advance the simulation to ``now`` (time.monotonic()): timers, heartbeat watchdog, motion."""
        with self._lock:
            dt = 0.0 if self._last_step is None else now - self._last_step
            self._last_step = now
            if self._silent:
                return
            self._timers(now)
            if (
                now >= self._watchdog_after
                and self._consumer_time_s > 0
                and self._master_seen_at is not None
                and not self._master_lost
                and now - self._master_seen_at > self._consumer_time_s
            ):
                self._master_lost = True
                self._on_master_lost()
            self._move(dt)
            outbox, self._outbox = self._outbox, []
        network = self._network
        if network is not None:
            for can_id, data in outbox:
                network.send_message(can_id, data)

    def postpone_watchdog(self, until: float) -> None:
        """The firmware loop itself was frozen (by the host, not by the master): judge the master's
        silence only once the frames that arrived meanwhile have been read (``SimulatedCart`` releases
        it then), at the latest at ``until``. Firmware on its own controller is never frozen along with
        its master; a simulated drive on a shared, starved machine is. (A gap between two of the
        master's heartbeats on the bus is judged as it is read, whatever this loop did.)"""
        with self._lock:
            self._watchdog_after = until

    def _timers(self, now: float) -> None:
        if self._boot_at is not None and now >= self._boot_at:
            self._boot_at = None
            self._boot()
        if self._switch_off_at is not None and now >= self._switch_off_at:
            self._switch_off_at = None
            if self._state is PowerState.QUICK_STOP_ACTIVE:
                self._set_state(PowerState.SWITCH_ON_DISABLED)
        if self._fault_at is not None and now >= self._fault_at:
            self._fault_at = None
            if self._state is PowerState.FAULT_REACTION_ACTIVE:
                self._set_state(PowerState.FAULT)
        if self._next_heartbeat is not None and now >= self._next_heartbeat:
            period = self._heartbeat_period_s
            # Late (a starved loop) restarts the rhythm rather than sending a burst.
            self._next_heartbeat = max(self._next_heartbeat + period, now + period / 2)
            self._outbox.append((0x700 + self.spec.node_id, bytes([_NMT_CODES[self.node.nmt.state]])))
            if self._network is not None:
                self.last_heartbeat_at = now

    def _move(self, dt: float) -> None:
        if self._state is not PowerState.OPERATION_ENABLED or self._mode != PROFILE_POSITION:
            return
        if self._controlword & CW_HALT or self._position == self._target:
            return
        travel = self._velocity * dt
        remaining = self._target - self._position
        if abs(remaining) <= travel:
            self._position = self._target
            if self._pending_target is not None:
                self._target, self._pending_target = self._pending_target, None
        else:
            self._position += math.copysign(travel, remaining)

    def _boot(self) -> None:
        """Self-test passed (transition 1), boot-up message, PRE-OPERATIONAL (starts the heartbeat)."""
        with self._lock:
            self._set_state(PowerState.SWITCH_ON_DISABLED)
            self._pdo_active = False
        if self._network is not None:
            self.node.nmt.send_command(0x81)  # reset node: boot-up message
            self.node.nmt.send_command(0x80)  # enter PRE-OPERATIONAL; starts the heartbeat (0x1017)

    def _start_heartbeat(self, heartbeat_time_ms: int) -> None:
        with self._lock:
            self._heartbeat_period_s = heartbeat_time_ms / 1000.0
            self._next_heartbeat = time.monotonic() if heartbeat_time_ms > 0 else None

    def _stop_heartbeat(self) -> None:
        with self._lock:
            self._heartbeat_period_s = 0.0
            self._next_heartbeat = None

    # -- CiA 402 ---------------------------------------------------------------------------------------

    def _set_state(self, state: PowerState) -> None:
        if state is not self._state:
            self._state = state
            self.state_log.append((time.monotonic(), state))

    def _statusword(self) -> int:
        word = self._state.pattern | SW_REMOTE
        if self._state in _POWERED:
            word |= SW_VOLTAGE_ENABLED
        if self._position == self._target or self._controlword & CW_HALT:
            word |= SW_TARGET_REACHED
        if self._setpoint_ack:
            word |= SW_SETPOINT_ACK
        return word

    def _on_controlword(self, controlword: int) -> None:
        previous, self._controlword = self._controlword, controlword
        state = self._state
        self.controlword_log.append(ControlwordRecord(time.monotonic(), controlword, state))
        if state is PowerState.FAULT:
            if controlword & CW_FAULT_RESET and not previous & CW_FAULT_RESET:
                self._fault_reset()  # transition 15
            return
        if state in (PowerState.NOT_READY_TO_SWITCH_ON, PowerState.FAULT_REACTION_ACTIVE):
            return
        if controlword & CW_FAULT_RESET:
            return  # a fault reset outside FAULT does nothing
        command = controlword & CW_COMMAND_MASK
        if state is PowerState.QUICK_STOP_ACTIVE:
            if command & 0x02 == 0:  # disable voltage (12)
                self._set_state(PowerState.SWITCH_ON_DISABLED)
            elif command == CW_ENABLE_OPERATION and quick_stop_stays_active(self._quick_stop_option):
                self._enter_operation_enabled()  # transition 16: the trap
            return
        if command & 0x02 == 0:  # disable voltage (7, 9, 10)
            self._halt_motion()
            self._set_state(PowerState.SWITCH_ON_DISABLED)
        elif command & 0x06 == 0x02:  # quick stop (11; 7 and 10 from the states without motion)
            if state is PowerState.OPERATION_ENABLED:
                self._quick_stop()
            elif state in (PowerState.READY_TO_SWITCH_ON, PowerState.SWITCHED_ON):
                self._set_state(PowerState.SWITCH_ON_DISABLED)
        elif command & 0x07 == 0x06:  # shutdown (2, 6, 8)
            if state in (PowerState.SWITCH_ON_DISABLED, PowerState.SWITCHED_ON, PowerState.OPERATION_ENABLED):
                self._halt_motion()
                self._set_state(PowerState.READY_TO_SWITCH_ON)
        elif command == CW_SWITCH_ON:  # switch on (3) / disable operation (5)
            if state in (PowerState.READY_TO_SWITCH_ON, PowerState.OPERATION_ENABLED):
                self._halt_motion()
                self._set_state(PowerState.SWITCHED_ON)
        elif command == CW_ENABLE_OPERATION:  # enable operation (4, 3+4)
            if state in (PowerState.READY_TO_SWITCH_ON, PowerState.SWITCHED_ON):
                self._enter_operation_enabled()
            elif state is PowerState.OPERATION_ENABLED:
                self._profile_position(previous, controlword)

    def _enter_operation_enabled(self) -> None:
        self._set_state(PowerState.OPERATION_ENABLED)
        # Enabled means holding the present position until a new set-point arrives.
        self._halt_motion()
        self._setpoint_ack = False
        self._switch_off_at = None
        self.quick_stopped = False
        self.quick_stopped_at = None

    def _profile_position(self, previous: int, controlword: int) -> None:
        if self._mode != PROFILE_POSITION:
            return
        if controlword & CW_NEW_SETPOINT and not previous & CW_NEW_SETPOINT:
            base = self._target if controlword & CW_RELATIVE else 0.0
            target = base + self._target_register
            if controlword & CW_CHANGE_IMMEDIATELY or self._position == self._target:
                self._target, self._pending_target = target, None
            else:
                self._pending_target = target
            self._setpoint_ack = True
            self.setpoint_log.append(
                SetpointRecord(time.monotonic(), self.spec.node_id, round(target), self._rx_timestamp)
            )
        elif previous & CW_NEW_SETPOINT and not controlword & CW_NEW_SETPOINT:
            self._setpoint_ack = False

    def _halt_motion(self) -> None:
        self._target = self._position  # the simulated motor stops at once
        self._pending_target = None

    def _quick_stop(self) -> None:
        self._halt_motion()
        self.quick_stopped = True
        self.quick_stopped_at = time.monotonic()
        option = self._quick_stop_option
        if option == 0:  # disable drive function: switch off at once
            self._set_state(PowerState.SWITCH_ON_DISABLED)
            return
        self._set_state(PowerState.QUICK_STOP_ACTIVE)
        if not quick_stop_stays_active(option):  # 1–4: the ramp, then SWITCH ON DISABLED
            self._switch_off_at = self.quick_stopped_at + self.quick_stop_ramp_s

    def _enter_fault(self, code: int, *, emcy: bool = True) -> None:
        self._halt_motion()
        self._set_state(PowerState.FAULT_REACTION_ACTIVE)
        self._fault_at = time.monotonic() + self.fault_reaction_s
        self._error_code = code
        self._error_register = _error_register(code)
        if emcy and self._network is not None and not self._silent:
            self.node.emcy.send(code, self._error_register)

    def _fault_reset(self) -> None:
        self._set_state(PowerState.SWITCH_ON_DISABLED)
        self._error_code = 0
        self._error_register = 0
        if self._network is not None and not self._silent:
            self.node.emcy.reset()

    def _on_master_lost(self) -> None:
        if self._network is not None:
            self.node.emcy.send(EMCY_HEARTBEAT_LOST, _error_register(EMCY_HEARTBEAT_LOST))
        log.warning("sim: %s lost the master's heartbeat", self.spec.label)
        option = self._abort_connection_option
        if option == 1:
            self._enter_fault(EMCY_HEARTBEAT_LOST, emcy=False)  # the EMCY went out above
        elif option == 2:
            self._halt_motion()
            self._set_state(PowerState.SWITCH_ON_DISABLED)
        elif option == 3:
            if self._state is PowerState.OPERATION_ENABLED:
                self._quick_stop()
            elif self._state in (PowerState.READY_TO_SWITCH_ON, PowerState.SWITCHED_ON):
                self._set_state(PowerState.SWITCH_ON_DISABLED)

    # -- object dictionary -------------------------------------------------------------------------

    def _on_read(self, index: int, subindex: int, od: od.ODVariable) -> int | None:
        with self._lock:
            match index:
                case 0x6041:
                    return self._statusword()
                case 0x6064:
                    return round(self._position)
                case 0x6061:
                    return self._mode
                case 0x1001:
                    return self._error_register
                case 0x603F:
                    return self._error_code
                case 0x605A:
                    return self._quick_stop_option
                case _:
                    return None  # a stored or default value

    def _on_write(self, index: int, subindex: int, od: od.ODVariable, data: bytes) -> None:
        value = od.decode_raw(data)
        assert isinstance(value, int)
        with self._lock:
            if index == 0x6040:
                self._on_controlword(value)
            elif index == 0x607A:
                self._target_register = value
            elif index == 0x6060:
                if value not in (0, PROFILE_POSITION):
                    raise SdoAbortedError(0x06090030)  # value range of parameter exceeded
                self._mode = value
            elif index == 0x6081:
                self._velocity = float(value)
            elif index == 0x6007:
                self._abort_connection_option = value
            elif index == 0x605A:
                fixed = self.fixed_quick_stop_option
                self._quick_stop_option = value if fixed is None else fixed
            elif index == 0x1016 and subindex == 1:
                self._configure_consumer(value)

    def _configure_consumer(self, value: int) -> None:
        network = self._network
        if network is not None and self._consumer_id:
            self._unsubscribe(network, 0x700 + self._consumer_id)
        self._consumer_id = (value >> 16) & 0x7F
        self._consumer_time_s = (value & 0xFFFF) / 1000.0
        # CiA 301: monitoring starts with the first heartbeat after (re)configuration.
        self._master_seen_at = None
        self._master_stamp = None
        self._master_lost = False
        if network is not None and self._consumer_id and self._consumer_time_s:
            network.subscribe(0x700 + self._consumer_id, self._on_master_heartbeat)

    # -- CAN receive thread ------------------------------------------------------------------------

    def _on_master_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        _elevate_receive_thread(self.realtime_priority)
        if self._silent:
            return
        with self._lock:
            previous, self._master_stamp = self._master_stamp, timestamp
            # Judged on the bus's clock, as firmware watching the wire would: a gap between two of the
            # master's frames longer than the consumer time is a loss, even if this process was frozen
            # along with the master and only reads both frames now.
            if previous is not None and timestamp - previous > self._consumer_time_s > 0 and not self._master_lost:
                self._master_lost = True
                self._on_master_lost()
            else:
                self._master_lost = False
            self._master_seen_at = time.monotonic()

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        # Runs after LocalNode's own NMT handler (subscribed first), which has updated nmt.state.
        if self._silent or len(data) < 2 or data[1] not in (0, self.node.id):
            return
        state = self.node.nmt.state
        if state == "INITIALISING":  # reset node / reset communication: boot again
            self._boot()
            return
        if state == "OPERATIONAL" and not self._pdo_active:
            self._load_pdos()
        elif state != "OPERATIONAL":
            self._pdo_active = False

    def _load_pdos(self) -> None:
        """Activate the PDOs as configured in 0x1400–0x1A03 (the master wrote them over SDO)."""
        network = self._network
        assert network is not None
        for cob_id in self._rpdos:
            self._unsubscribe(network, cob_id)
        rpdos = [p for p in (self._read_pdo(0x1400 + n, 0x1600 + n) for n in range(4)) if p]
        tpdos = [p for p in (self._read_pdo(0x1800 + n, 0x1A00 + n) for n in range(4)) if p]
        with self._lock:
            self._rpdos = {p.cob_id: p for p in rpdos}
            self._tpdos = tpdos
            self._sync_count = 0
            self._pdo_active = True
        for cob_id in self._rpdos:
            network.subscribe(cob_id, self._on_rpdo)

    def _read_pdo(self, comm_index: int, map_index: int) -> _Pdo | None:
        raw = self.read
        cob_id = raw(comm_index, 1)
        if cob_id & 1 << 31:
            return None
        entries = []
        for subindex in range(1, raw(map_index, 0) + 1):
            entry = raw(map_index, subindex)
            entries.append((entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF))
        return _Pdo(cob_id & 0x7FF, raw(comm_index, 2), tuple(entries))

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        _elevate_receive_thread(self.realtime_priority)
        pdo = self._rpdos.get(can_id)
        if self._silent or not self._pdo_active or pdo is None:
            return
        chunks: list[tuple[int, int, bytes]] = []
        offset = 0
        for index, subindex, bits in pdo.entries:
            chunks.append((index, subindex, bytes(data[offset : offset + bits // 8])))
            offset += bits // 8
        # The controlword acts on what the other entries carry (the target): write it last.
        chunks.sort(key=lambda chunk: chunk[0] == 0x6040)
        with self._lock:
            self._rx_timestamp = timestamp
            try:
                for index, subindex, chunk in chunks:
                    self.node.set_data(index, subindex, chunk)
            except SdoAbortedError as exc:
                log.warning("sim: %s rejected RPDO 0x%03X: %s", self.spec.label, can_id, exc)
            finally:
                self._rx_timestamp = None

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        _elevate_receive_thread(self.realtime_priority)
        network = self._network
        if self._silent or not self._pdo_active or network is None:
            return
        frames = []
        with self._lock:
            self._sync_count += 1
            for pdo in self._tpdos:
                if 1 <= pdo.transmission_type <= 240 and self._sync_count % pdo.transmission_type == 0:
                    payload = b"".join(self.node.get_data(i, s)[: bits // 8] for i, s, bits in pdo.entries)
                    frames.append((pdo.cob_id, payload))
        for cob_id, payload in frames:
            network.send_message(cob_id, payload)

    def _unsubscribe(self, network: canopen.Network, can_id: int) -> None:
        """Drop this drive's callbacks for ``can_id``; other drives on the same id stay subscribed."""
        for callback in list(network.subscribers.get(can_id, [])):
            if getattr(callback, "__self__", None) is self:
                network.unsubscribe(can_id, callback)


class SimulatedCart:
    """The cart's drives (``config.drives``) on one CAN bus, their firmware loop in a 1 kHz thread.

    ``bus``: the python-can bus to sit on; by default python-can's ``virtual`` bus named
    ``config.channel`` (what an in-process master with ``interface = "virtual"`` joins; a master in
    another process joins through ``sim.can_gateway``). A given bus stays the caller's.
    ``realtime_priority``: SCHED_FIFO priority of the firmware loop and the receive thread (0: normal
    scheduling); ``quick_stop_ramp_s``: every drive's (``SimulatedDrive``).
    """

    def __init__(
        self,
        config: CanConfig,
        bus: can.BusABC | None = None,
        *,
        step_period_s: float = 0.001,
        profile_velocity: int = DEFAULT_PROFILE_VELOCITY,
        realtime_priority: int = SIM_REALTIME_PRIORITY,
        quick_stop_ramp_s: float = 0.02,
    ) -> None:
        self.config = config
        self.drives: dict[int, SimulatedDrive] = {
            spec.node_id: SimulatedDrive(spec, profile_velocity=profile_velocity, quick_stop_ramp_s=quick_stop_ramp_s)
            for spec in config.drives
        }
        self._given_bus = bus
        self._bus: can.BusABC | None = None
        self._network: canopen.Network | None = None
        self._step_period_s = step_period_s
        self._realtime_priority = realtime_priority
        for drive in self.drives.values():
            drive.realtime_priority = realtime_priority
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Join the bus and boot every drive (boot-up, PRE-OPERATIONAL). Raises ``can.CanError``."""
        from can.interfaces.virtual import VirtualBus

        self._bus = self._given_bus or VirtualBus(channel=self.config.channel)
        network = canopen.Network(self._bus)
        network.NOTIFIER_CYCLE = 0.05  # bounds how long stop() waits for the receive thread
        network.connect()
        self._network = network
        for drive in self.drives.values():
            drive.attach(network)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-drives", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Power the drives off: no more frames, thread stopped, bus released. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for drive in self.drives.values():
            drive.detach()
        network, self._network = self._network, None
        if network is not None and network.notifier is not None:
            network.notifier.stop(timeout=1.0)
        bus, self._bus = self._bus, None
        if bus is not None and bus is not self._given_bus:
            bus.shutdown()

    def joints(self) -> Joints:
        """The endoscope's joint angles from the drives' actual positions (what the phantom renders)."""
        return counts_to_joints({i: d.position_counts for i, d in self.drives.items()}, self.config.drives)

    def states(self) -> dict[int, PowerState]:
        """Per node id: the drive's CiA 402 power state."""
        return {i: d.state for i, d in self.drives.items()}

    @property
    def quick_stopped(self) -> dict[int, bool]:
        """Per node id: has the drive quick-stopped since it was last enabled."""
        return {i: d.quick_stopped for i, d in self.drives.items()}

    @property
    def quick_stop_times(self) -> dict[int, float | None]:
        """Per node id: time.monotonic() of the drive's quick stop since it was last enabled."""
        return {i: d.quick_stopped_at for i, d in self.drives.items()}

    @property
    def setpoint_log(self) -> list[SetpointRecord]:
        """Every set-point the drives accepted, oldest first."""
        return sorted((r for d in self.drives.values() for r in d.setpoint_log), key=lambda r: r.received_mono)

    def _run(self) -> None:
        make_current_thread_realtime(self._realtime_priority, "the simulated drives' firmware loop")
        planned = time.monotonic() + self._step_period_s
        deferred = False
        while not self._stop.wait(max(0.0, planned - time.monotonic())):
            now = time.monotonic()
            if now - planned > _FROZEN_AFTER_S:
                deferred = True
                for drive in self.drives.values():
                    drive.postpone_watchdog(now + 0.5)
            elif deferred and self._receive_queue_empty():
                deferred = False
                for drive in self.drives.values():
                    drive.postpone_watchdog(now)
            for drive in self.drives.values():
                drive.step(now)
            planned = max(planned + self._step_period_s, now)

    def _receive_queue_empty(self) -> bool:
        """Whether the receive thread has read every frame that reached the bus (a virtual bus's queue)."""
        incoming = getattr(self._bus, "queue", None)
        return incoming is None or incoming.empty()

    def __enter__(self) -> SimulatedCart:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()
