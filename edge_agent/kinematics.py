"""The paper's fixed joint increments Δθ(a) (eq. 2) and the clamp every motor command goes through.

θ = (θx, θy, θz): the bend X and bend Y knob angles and the insertion roller angle (``Joints``).
A bending action with image direction (bx, by) (x right, y down) turns the knobs by
``Δθx = bx · bend_step_rad`` and ``Δθy = −by · bend_step_rad``: positive θx bends the tip right,
positive θy bends it up, a diagonal moves both knobs by a full step. ``forward`` / ``backward``
turn the insertion roller by ``±insertion_step_rad``; ``stop`` is zero.

``clamp(current, requested)`` is the last software gate before the drives: per joint, first the
rate limit (at most ``max_step_rad`` away from ``current``), then the joint limits. Both are pure
functions of their arguments; neither reads a clock or a device.
"""

from __future__ import annotations

import math

from edge_agent.config import KinematicsConfig
from services.domain import Action, Joints


def delta(action: Action, config: KinematicsConfig) -> Joints:
    """Δθ(a): the fixed joint increment of one action, radians."""
    if action is Action.FORWARD:
        return Joints(0.0, 0.0, config.insertion_step_rad)
    if action is Action.BACKWARD:
        return Joints(0.0, 0.0, -config.insertion_step_rad)
    bx, by = action.bend_direction  # (0, 0) for stop
    # Image y points down, θy points up: an "up" action (by = −1) is a positive θy step.
    return Joints(bx * config.bend_step_rad, -by * config.bend_step_rad, 0.0)


def joint_limits(
    config: KinematicsConfig,
) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
    """(low, high) of θx, θy, θz, radians."""
    return (
        (-config.theta_x_limit_rad, config.theta_x_limit_rad),
        (-config.theta_y_limit_rad, config.theta_y_limit_rad),
        (config.theta_z_min_rad, config.theta_z_max_rad),
    )


def within_limits(joints: Joints, config: KinematicsConfig) -> bool:
    """True when every angle is finite and inside its joint limits (bounds included)."""
    return all(
        math.isfinite(value) and low <= value <= high
        for value, (low, high) in zip(joints.as_tuple(), joint_limits(config), strict=True)
    )


def clamp(current: Joints, requested: Joints, config: KinematicsConfig) -> tuple[Joints, bool]:
    """Limit ``requested`` to what may be commanded from ``current``; returns (target, clamped).

    Per joint: the change from ``current`` is cut to ``±max_step_rad`` (rate limit), then the angle
    is cut to the joint limits. ``clamped`` is True when any joint of the target differs from the
    request. A joint that is already outside its limits (the drives reported it there) is never
    pushed further out and never jumps back: it may stay or move toward the range, still at most
    ``max_step_rad``, so the rate limit holds for every command.

    Raises ``ValueError`` for a non-finite angle: NaN would slip through every comparison below.
    """
    values = (*current.as_tuple(), *requested.as_tuple())
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"cannot clamp non-finite joint angles: current {current}, requested {requested}")
    step = config.max_step_rad
    target: list[float] = []
    for now, wanted, (low, high) in zip(current.as_tuple(), requested.as_tuple(), joint_limits(config), strict=True):
        # Keep the requested float itself when it is within the rate limit: recomputing it as
        # now + (wanted − now) can differ in the last bit and would report a spurious clamp.
        value = wanted if abs(wanted - now) <= step else now + math.copysign(step, wanted - now)
        value = min(max(value, min(low, now)), max(high, now))
        target.append(value)
    clamped_target = Joints(*target)
    return clamped_target, clamped_target != requested
