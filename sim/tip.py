"""Where the tip really is, given the drives' positions and their history (``TipMechanics``).

The edge commands joint angles and the drives report them; a tendon-driven bending section and
friction rollers do not deliver them exactly. ``TipMechanics`` keeps, in the simulator, the state
that makes the tip's pose depend on history (``TipConditions`` in sim.difficulty):

* **backlash** (the play operator, per knob): after a reversal the knob must turn through the dead
  band ``backlash_rad`` before the tendon pulls again, so the same knob angle bends the tip
  differently depending on the way it came (hysteresis);
* **dead zone**: around the straight tip the tendons are slack for ``dead_zone_rad`` each way;
  beyond it the knob bends the tip by ``bend_efficiency`` of the nominal gain;
* **roller slip**: of each movement of the rollers, a share ``slip(depth, direction)`` is lost, so
  the depth actually travelled is the integral of (1 − slip) over the rollers' path; a tip blocked
  by tissue (the papilla's face, a stone) does not advance at all: the rollers slip on the shaft;
* **the branch**: crossing a bifurcation, the tip enters the branch it points into, and stays in it
  until it is withdrawn before the junction.

``TipPlacement`` is the result: the *effective* joints (knob angles as the tendons deliver them, the
roller angle of the depth travelled) and the branch. ``sim.anatomy.Anatomy.tip_pose`` maps it to the
camera pose. With every effect off (``TipConditions.ideal``) the placement is the commanded joints,
as on the phantom before these effects existed. The mechanics are rate-independent: sampling the
drives' motion more or less often along the same path gives the same placement (the slip integral
is taken in steps of at most ``_SLIP_STEP_MM``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from services.domain import Joints
from sim.anatomy import Anatomy, Branch, ScopeConfig
from sim.difficulty import TipConditions

# Largest depth step of the slip integral, mm.
_SLIP_STEP_MM = 0.1


@dataclass(frozen=True, slots=True)
class TipPlacement:
    """The tip's effective joints (what the tendons and rollers delivered) and its duct branch."""

    joints: Joints
    branch: Branch = Branch.STONE


class TipMechanics:
    """The stateful map from commanded joints to ``TipPlacement`` (module docstring)."""

    def __init__(
        self, conditions: TipConditions, anatomy: Anatomy, scope: ScopeConfig, start_branch: Branch | None = None
    ) -> None:
        self.conditions, self.anatomy, self.scope = conditions, anatomy, scope
        # The branch a scope set down past the junction is on (``place``); None: the one it points into.
        self.start_branch = start_branch
        self._commanded: Joints | None = None
        self._play = (0.0, 0.0)  # backlash outputs per knob (knob angle the tendon follows)
        self._depth = 0.0  # mm travelled along the guide
        self._branch = Branch.STONE
        self._placement: TipPlacement | None = None

    @property
    def placement(self) -> TipPlacement | None:
        """The latest placement (None before ``place``)."""
        return self._placement

    def place(self, commanded: Joints) -> TipPlacement:
        """Start here with no history (the scope set down at ``commanded``, the tendons centred; past
        the junction on ``start_branch`` where given, else on the branch it points into)."""
        self._commanded = commanded
        self._play = (commanded.theta_x, commanded.theta_y)
        self._depth = self.scope.roller_radius_mm * commanded.theta_z
        self._branch = branch_at(self.anatomy, self.scope, self._bend(), self._depth, self.conditions.free_length_mm)
        junction = self.anatomy.junction_sigma
        if (
            self.start_branch is not None
            and junction is not None
            and self._depth - self.anatomy.entry_depth_mm > junction
        ):
            self._branch = self.start_branch
        return self._settle()

    def move(self, commanded: Joints) -> TipPlacement:
        """The drives moved to ``commanded``: follow them with backlash, slip and the branch."""
        previous = self._commanded
        if previous is None:
            return self.place(commanded)
        c = self.conditions
        before = self._depth
        if c.ideal:
            self._commanded, self._play = commanded, (commanded.theta_x, commanded.theta_y)
            self._depth = self.scope.roller_radius_mm * commanded.theta_z
        else:
            half = c.backlash_rad / 2.0
            self._play = (
                _play(self._play[0], commanded.theta_x, half),
                _play(self._play[1], commanded.theta_y, half),
            )
            self._depth = self._slide(self._depth, self.scope.roller_radius_mm * (commanded.theta_z - previous.theta_z))
            self._commanded = commanded
        junction = self.anatomy.junction_sigma
        sigma = self._depth - self.anatomy.entry_depth_mm
        if junction is None or sigma <= junction:
            self._branch = Branch.STONE
        elif before - self.anatomy.entry_depth_mm <= junction:  # crossed it just now: the tip chooses
            self._branch = branch_at(self.anatomy, self.scope, self._bend(), self._depth, c.free_length_mm)
        return self._settle()

    def _slide(self, depth: float, travel: float) -> float:
        """Depth after the rollers moved ``travel`` mm along the shaft, less the slip on the way."""
        steps = max(1, math.ceil(abs(travel) / _SLIP_STEP_MM - 1e-6))  # a whole number of steps stays one
        step = travel / steps
        for _ in range(steps):
            depth += step * (1.0 - self.conditions.slip(depth, step > 0))
        return depth

    def _bend(self) -> tuple[float, float]:
        """Effective knob angles: past the dead zone, times the efficiency."""
        c = self.conditions
        return (
            c.bend_efficiency * _dead_zone(self._play[0], c.dead_zone_rad),
            c.bend_efficiency * _dead_zone(self._play[1], c.dead_zone_rad),
        )

    def _settle(self) -> TipPlacement:
        bend = self._bend()
        joints = Joints(bend[0], bend[1], self._depth / self.scope.roller_radius_mm)
        if not self.conditions.ideal:
            # A tip held by tissue does not advance: the rollers slip on the shaft, nothing is stored.
            pose = self.anatomy.tip_pose(joints, self.scope, self._branch, self.conditions.free_length_mm)
            if pose.depth_mm < self._depth - 1e-9:
                self._depth = pose.depth_mm
                joints = replace(joints, theta_z=self._depth / self.scope.roller_radius_mm)
        self._placement = TipPlacement(joints, self._branch)
        return self._placement


def branch_at(
    anatomy: Anatomy, scope: ScopeConfig, bend: tuple[float, float], depth_mm: float, free_length_mm: float
) -> Branch:
    """The branch a tip with knob angles ``bend`` enters at the junction (the one whose axis is
    nearest its pointing direction there); ``STONE`` before the junction or without one."""
    junction = anatomy.junction_sigma
    if junction is None or anatomy.stone_branch is None or anatomy.side_branch is None:
        return Branch.STONE
    if depth_mm - anatomy.entry_depth_mm <= junction:
        return Branch.STONE
    at = Joints(bend[0], bend[1], (anatomy.entry_depth_mm + junction) / scope.roller_radius_mm)
    pointing = anatomy.tip_pose(at, scope, Branch.STONE, free_length_mm).rotation[:, 2]
    stone = float(pointing @ anatomy.stone_branch.centreline.tangents[0])
    side = float(pointing @ anatomy.side_branch.centreline.tangents[0])
    return Branch.STONE if stone >= side else Branch.SIDE


def _play(output: float, command: float, half_band: float) -> float:
    """The backlash (play) operator: the output follows only once the input leaves its dead band."""
    if command > output + half_band:
        return command - half_band
    if command < output - half_band:
        return command + half_band
    return output


def _dead_zone(angle: float, zone: float) -> float:
    if zone <= 0.0:
        return angle
    return math.copysign(max(abs(angle) - zone, 0.0), angle)
