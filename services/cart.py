"""The cart's transmission: how the paper's three angles map onto the four drives.

Bend X and bend Y knobs have one drive each; insertion is two grooved rollers turning in opposite
directions (paper Sec. III-A). Drives count encoder increments; everything above this module speaks
radians. The edge's CANopen master and the simulated drives both use this table, so a set-point and
the position the simulator reads back are converted the same way.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from services.domain import Joints

# A 4096-line quadrature encoder on the motor shaft.
DEFAULT_COUNTS_PER_RAD = 4 * 4096 / (2 * math.pi)


@dataclass(frozen=True, slots=True)
class DriveSpec:
    name: str  # bend_x, bend_y, roller_a, roller_b
    node_id: int  # CANopen node id, 1..127
    joint: str  # which angle drives it: theta_x, theta_y or theta_z
    sign: int = 1  # +1 or -1 (roller B turns opposite to roller A)
    counts_per_rad: float = DEFAULT_COUNTS_PER_RAD

    @property
    def label(self) -> str:
        return f"node {self.node_id} ({self.name.replace('_', ' ')})"


DEFAULT_DRIVES: tuple[DriveSpec, ...] = (
    DriveSpec("bend_x", 1, "theta_x"),
    DriveSpec("bend_y", 2, "theta_y"),
    DriveSpec("roller_a", 3, "theta_z", +1),
    DriveSpec("roller_b", 4, "theta_z", -1),
)


def joints_to_counts(joints: Joints, drives: tuple[DriveSpec, ...] = DEFAULT_DRIVES) -> dict[int, int]:
    """Target position of every drive, encoder counts, keyed by node id."""
    return {d.node_id: round(d.sign * getattr(joints, d.joint) * d.counts_per_rad) for d in drives}


def counts_to_joints(counts: Mapping[int, int], drives: tuple[DriveSpec, ...] = DEFAULT_DRIVES) -> Joints:
    """Joint angles from drive positions; drives sharing a joint (the rollers) are averaged."""
    sums: dict[str, list[float]] = {"theta_x": [], "theta_y": [], "theta_z": []}
    for d in drives:
        if d.node_id in counts:
            sums[d.joint].append(d.sign * counts[d.node_id] / d.counts_per_rad)
    return Joints(**{k: (sum(v) / len(v) if v else 0.0) for k, v in sums.items()})
