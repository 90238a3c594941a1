"""CiA 402 vocabulary shared by the CANopen master and the simulated drives: the power states and their
statusword patterns, the controlword commands and bits of profile position mode, what the quick stop
option code 0x605A means, and builders for object-dictionary entries.

The one fact both sides must agree on (NOTES.md, CiA 402 transition 16): "enable operation" (controlword
bits 0–3 all set, 0x000F) takes a drive from QUICK STOP ACTIVE back to OPERATION ENABLED when its quick
stop option code is 5–8. Every set-point of profile position mode carries that pattern, so a master may
only send set-points to a drive whose newest statusword says OPERATION ENABLED.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence

from canopen import objectdictionary as od

# Controlword (0x6040) commands of the power state machine (bits 0–3; bit 7 is fault reset).
CW_DISABLE_VOLTAGE = 0x0000  # transitions 7, 9, 10, 12 → SWITCH ON DISABLED
CW_QUICK_STOP = 0x0002  # transition 11 (7 and 10 from the states without motion)
CW_SHUTDOWN = 0x0006  # transitions 2, 6, 8 → READY TO SWITCH ON
CW_SWITCH_ON = 0x0007  # transition 3 (and 5, disable operation) → SWITCHED ON
CW_ENABLE_OPERATION = 0x000F  # transition 4 (and 16 from QUICK STOP ACTIVE, 0x605A 5–8)
CW_COMMAND_MASK = 0x000F
# Controlword bits beyond the power state machine's commands.
CW_NEW_SETPOINT = 1 << 4
CW_CHANGE_IMMEDIATELY = 1 << 5
CW_RELATIVE = 1 << 6
CW_FAULT_RESET = 1 << 7
CW_HALT = 1 << 8
# Statusword (0x6041) bits.
SW_VOLTAGE_ENABLED = 1 << 4
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_SETPOINT_ACK = 1 << 12

PROFILE_POSITION = 1  # 0x6060 / 0x6061


class PowerState(enum.Enum):
    """The CiA 402 power states; the value is ``(mask, pattern)`` of the statusword's bits 0–3, 5, 6."""

    NOT_READY_TO_SWITCH_ON = (0x4F, 0x00)
    SWITCH_ON_DISABLED = (0x4F, 0x40)
    READY_TO_SWITCH_ON = (0x6F, 0x21)
    SWITCHED_ON = (0x6F, 0x23)
    OPERATION_ENABLED = (0x6F, 0x27)
    QUICK_STOP_ACTIVE = (0x6F, 0x07)
    FAULT_REACTION_ACTIVE = (0x4F, 0x0F)
    FAULT = (0x4F, 0x08)

    @property
    def pattern(self) -> int:
        """The state's bits as a drive puts them in its statusword."""
        return self.value[1]

    @property
    def label(self) -> str:
        """The standard's name, e.g. ``"QUICK STOP ACTIVE"``."""
        return self.name.replace("_", " ")

    @property
    def is_fault(self) -> bool:
        return self in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE)

    @property
    def why(self) -> str:
        """What puts a drive in this state when its master did not: for an operator's message."""
        return _WHY[self]

    @classmethod
    def from_statusword(cls, statusword: int) -> PowerState:
        """The state a statusword reports. Every 16-bit value maps to one (NOT READY TO SWITCH ON at worst)."""
        for state in cls:
            mask, pattern = state.value
            if statusword & mask == pattern:
                return state
        # Patterns the standard leaves undefined (e.g. 0x0001): the drive is not ready, whatever it means.
        return cls.NOT_READY_TO_SWITCH_ON


_WHY = {
    PowerState.NOT_READY_TO_SWITCH_ON: "it is restarting: a power loss or a reset",
    PowerState.SWITCH_ON_DISABLED: "its power stage is off: safe torque off, its enable input, or a quick stop",
    PowerState.READY_TO_SWITCH_ON: "disabled from outside this master: another master or a vendor tool",
    PowerState.SWITCHED_ON: "disabled from outside this master: another master or a vendor tool",
    PowerState.OPERATION_ENABLED: "enabled",
    PowerState.QUICK_STOP_ACTIVE: "its stop input or watchdog",
    PowerState.FAULT_REACTION_ACTIVE: "a drive fault without an EMCY: read its error history (0x1003)",
    PowerState.FAULT: "a drive fault without an EMCY: read its error history (0x1003)",
}


def quick_stop_stays_active(option_code: int) -> bool:
    """Whether a drive with quick stop option code 0x605A = ``option_code`` stays in QUICK STOP ACTIVE
    after it has stopped (5–8, where transition 16 can re-enable it), rather than going on to SWITCH ON
    DISABLED (1–4; 0 switches off at once)."""
    return 5 <= option_code <= 8


def od_variable(
    index: int, subindex: int, name: str, data_type: int, access: str = "rw", default: int | None = None
) -> od.ODVariable:
    """One object-dictionary entry; entries of the device profile area (≥ 0x6000) are PDO-mappable."""
    var = od.ODVariable(name, index, subindex)
    var.data_type = data_type
    var.access_type = access
    var.default = default
    var.pdo_mappable = index >= 0x6000
    return var


def od_record(index: int, name: str, members: Sequence[od.ODVariable], sub0_access: str = "ro") -> od.ODRecord:
    """A record with its sub-index 0 ("highest sub-index supported") filled in."""
    record = od.ODRecord(name, index)
    highest = max(m.subindex for m in members)
    record.add_member(od_variable(index, 0, "Highest sub-index supported", od.UNSIGNED8, sub0_access, highest))
    for member in members:
        record.add_member(member)
    return record
