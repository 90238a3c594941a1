"""CiA 402 vocabulary shared by the CANopen master and the simulated drives: controlword and
statusword bits of profile position mode, and builders for object-dictionary entries."""

from __future__ import annotations

from collections.abc import Sequence

from canopen import objectdictionary as od

# Controlword (0x6040) bits beyond the power state machine's commands.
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
