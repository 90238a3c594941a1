"""bench/edge_soak.py's classification of latched faults: what counts against the camera rate."""

from __future__ import annotations

import pytest

from bench.edge_soak import fault_kind
from protos import pb
from services.domain import FallbackReason
from services.wire import REASON_TO_PB


@pytest.mark.parametrize(
    ("reason", "fault", "kind"),
    [
        (FallbackReason.CAMERA_STALE, "camera stale: no fresh endoscope frame", "infrastructure: camera_stale"),
        (FallbackReason.DRIVE_FAULT, "drive 3 lost the heartbeat", "infrastructure: drive_fault"),
        (FallbackReason.EXHAUSTED, "fallback exhausted after 4 retreats (last: deadline_miss)", "timing"),
        (FallbackReason.EXHAUSTED, "fallback exhausted after 4 retreats (last: wall_contact_local)", "policy"),
        (FallbackReason.WALL_CONTACT_LIMIT, "13 wall contacts in this stage", "policy"),
    ],
)
def test_each_latched_fault_has_its_kind(reason: FallbackReason, fault: str, kind: str) -> None:
    state = pb.EdgeState(mode=pb.MODE_FAULT, fault=fault, last_fallback=REASON_TO_PB[reason])
    assert fault_kind(state).startswith(kind)
