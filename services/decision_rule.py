"""The paper's labelling and decision rule (Sec. III-B, eq. 3), shared by the reference backend and
the expert labeller so that a baseline and its labels can never disagree on what the rule is.

Given the grounded target box of the current stage, the rule compares the target centre ``p_t`` with
the image centre ``p_c``:

* wall contact → the safety label: box (0, 0, 1, 1), ``backward`` (Sec. IV-C);
* calculus stage, calculus centred and close → ``stop``;
* ``‖p_t − p_c‖ ≤ τ`` (the 44-pixel focus region, τ = 44 px at 640×480) → ``forward``;
* otherwise the bend ``argmin_a ‖p_t(a) − p_c‖``, with ``p_t(a) = p_t − k·d(a)``: bending toward
  ``d(a)`` moves the image content by ``k`` pixels the other way. Ties go to the first action of
  ``BEND_ACTIONS`` (diagonals first), so the rule is deterministic.

A target that is not visible yields a retreat over the whole image (the model cannot ground it; the
edge treats it like the wall-contact label and bounds how often it may happen).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.domain import BEND_ACTIONS, WHOLE_IMAGE, Action, Box, Stage, Target


@dataclass(frozen=True, slots=True)
class RuleConfig:
    # Radius of the focus region around the image centre, pixels at the frame's resolution.
    focus_radius_px: float = 44.0
    # Image shift a single bend step is expected to cause, pixels (the rule's p_t(a) model).
    bend_shift_px: float = 40.0
    # Calculus box area (fraction of the image) from which it counts as close enough to stop.
    calculus_close_area: float = 0.04


@dataclass(frozen=True, slots=True)
class RuleDecision:
    target: Target
    box: Box
    action: Action


def centre_offset_px(box: Box, width: int, height: int) -> tuple[float, float]:
    """Offset of the box centre from the image centre, pixels (x right, y down)."""
    cx, cy = box.centre
    return ((cx - 0.5) * width, (cy - 0.5) * height)


def is_centred(box: Box, width: int, height: int, config: RuleConfig = RuleConfig()) -> bool:
    dx, dy = centre_offset_px(box, width, height)
    return math.hypot(dx, dy) <= config.focus_radius_px


def best_bend(dx: float, dy: float, shift_px: float) -> Action:
    """The bend that brings a target at offset (dx, dy) closest to the centre (eq. 3's argmin)."""

    def predicted_distance(action: Action) -> float:
        bx, by = action.bend_direction
        return math.hypot(dx - shift_px * bx, dy - shift_px * by)

    return min(BEND_ACTIONS, key=predicted_distance)


def decide(
    stage: Stage,
    target_box: Box | None,
    *,
    wall_contact: bool,
    width: int = 640,
    height: int = 480,
    config: RuleConfig = RuleConfig(),
) -> RuleDecision:
    """Apply the paper's rule to the stage's target box (``None``: not visible)."""
    if wall_contact:
        return RuleDecision(Target.WALL, WHOLE_IMAGE, Action.BACKWARD)
    target = stage.target
    if target_box is None:
        return RuleDecision(target, WHOLE_IMAGE, Action.BACKWARD)
    dx, dy = centre_offset_px(target_box, width, height)
    if math.hypot(dx, dy) > config.focus_radius_px:
        return RuleDecision(target, target_box, best_bend(dx, dy, config.bend_shift_px))
    if stage is Stage.CALCULUS_LOCALISATION and target_box.area >= config.calculus_close_area:
        return RuleDecision(target, target_box, Action.STOP)
    return RuleDecision(target, target_box, Action.FORWARD)


def is_wall_contact_label(box: Box, action: Action, tolerance: float = 0.02) -> bool:
    """True for the paper's wall-contact output: a box covering the image with ``backward``."""
    return action is Action.BACKWARD and all(
        abs(a - b) <= tolerance for a, b in zip((box.x, box.y, box.w, box.h), (0.0, 0.0, 1.0, 1.0), strict=True)
    )
