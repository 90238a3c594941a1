"""The paper's increments Δθ(a) and the clamp every motor command goes through."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge_agent.config import KinematicsConfig
from edge_agent.kinematics import clamp, delta, joint_limits, within_limits
from services.domain import Action, Joints

DEFAULT = KinematicsConfig()  # bend 0.06, insertion 0.4, limits ±1.2 / ±1.2 / [−2, 40], step 0.5
B, Z = DEFAULT.bend_step_rad, DEFAULT.insertion_step_rad


@pytest.mark.parametrize(
    ("action", "expected"),
    [
        # Image x right / y down; +θx bends right, +θy bends up; diagonals move both knobs a full step.
        (Action.LEFT_UP, (-B, B, 0.0)),
        (Action.LEFT_DOWN, (-B, -B, 0.0)),
        (Action.RIGHT_UP, (B, B, 0.0)),
        (Action.RIGHT_DOWN, (B, -B, 0.0)),
        (Action.LEFT, (-B, 0.0, 0.0)),
        (Action.RIGHT, (B, 0.0, 0.0)),
        (Action.UP, (0.0, B, 0.0)),
        (Action.DOWN, (0.0, -B, 0.0)),
        (Action.FORWARD, (0.0, 0.0, Z)),
        (Action.BACKWARD, (0.0, 0.0, -Z)),
        (Action.STOP, (0.0, 0.0, 0.0)),
    ],
)
def test_delta_is_the_papers_fixed_increment(action: Action, expected: tuple[float, float, float]) -> None:
    assert delta(action, DEFAULT).as_tuple() == expected


def test_every_action_has_an_increment() -> None:
    assert {a for a in Action if delta(a, DEFAULT) != Joints()} == set(Action) - {Action.STOP}


def test_delta_scales_with_the_configured_steps() -> None:
    config = KinematicsConfig(bend_step_rad=0.1, insertion_step_rad=0.25)
    assert delta(Action.RIGHT_UP, config) == Joints(0.1, 0.1, 0.0)
    assert delta(Action.BACKWARD, config) == Joints(0.0, 0.0, -0.25)


@pytest.mark.parametrize(
    ("current", "requested", "expected", "clamped"),
    [
        pytest.param((0.0, 0.0, 0.0), (0.06, -0.06, 0.4), (0.06, -0.06, 0.4), False, id="inside"),
        pytest.param((0.0, 0.0, 0.0), (0.8, -0.8, 0.9), (0.5, -0.5, 0.5), True, id="rate-limit-each-joint"),
        pytest.param((0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (0.5, 0.0, 0.0), False, id="rate-limit-bound-included"),
        pytest.param((1.15, 0.0, 0.0), (1.21, 0.0, 0.0), (1.2, 0.0, 0.0), True, id="theta-x-upper"),
        pytest.param((0.0, -1.18, 0.0), (0.0, -1.24, 0.0), (0.0, -1.2, 0.0), True, id="theta-y-lower"),
        pytest.param((0.0, 0.0, -1.8), (0.0, 0.0, -2.2), (0.0, 0.0, -2.0), True, id="theta-z-min"),
        pytest.param((0.0, 0.0, 39.9), (0.0, 0.0, 40.3), (0.0, 0.0, 40.0), True, id="theta-z-max"),
        pytest.param((1.0, 0.0, 0.0), (1.9, 0.0, 0.0), (1.2, 0.0, 0.0), True, id="rate-then-joint-limit"),
        pytest.param((1.2, 0.0, 0.0), (1.26, 0.0, 0.0), (1.2, 0.0, 0.0), True, id="at-limit-holds"),
        # Reported outside the limits: never further out, never a jump back beyond the rate limit.
        pytest.param((1.5, 0.0, 0.0), (1.56, 0.0, 0.0), (1.5, 0.0, 0.0), True, id="outside-not-further"),
        pytest.param((3.0, 0.0, 0.0), (0.0, 0.0, 0.0), (2.5, 0.0, 0.0), True, id="outside-back-at-rate"),
        pytest.param((1.5, 0.0, 0.0), (1.44, 0.0, 0.0), (1.44, 0.0, 0.0), False, id="outside-toward-range"),
    ],
)
def test_clamp_table(
    current: tuple[float, float, float],
    requested: tuple[float, float, float],
    expected: tuple[float, float, float],
    clamped: bool,
) -> None:
    target, was_clamped = clamp(Joints(*current), Joints(*requested), DEFAULT)
    assert target.as_tuple() == pytest.approx(expected, abs=1e-12)
    assert was_clamped is clamped


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_clamp_refuses_non_finite_angles(bad: float) -> None:
    with pytest.raises(ValueError, match="non-finite"):
        clamp(Joints(), Joints(bad, 0.0, 0.0), DEFAULT)
    with pytest.raises(ValueError, match="non-finite"):
        clamp(Joints(0.0, 0.0, bad), Joints(), DEFAULT)


def test_within_limits() -> None:
    assert within_limits(Joints(1.2, -1.2, 40.0), DEFAULT)
    assert not within_limits(Joints(1.21, 0.0, 0.0), DEFAULT)
    assert not within_limits(Joints(0.0, 0.0, -2.01), DEFAULT)
    assert not within_limits(Joints(math.nan, 0.0, 0.0), DEFAULT)


def test_clamp_and_delta_do_not_touch_the_config() -> None:
    config = KinematicsConfig()
    before = dataclasses.asdict(config)
    clamp(Joints(), Joints(9.0, 9.0, 9.0), config)
    delta(Action.LEFT_UP, config)
    assert dataclasses.asdict(config) == before


# --- properties -------------------------------------------------------------------------------------

configs = st.builds(
    KinematicsConfig,
    bend_step_rad=st.floats(0.0, 0.5),
    insertion_step_rad=st.floats(0.01, 1.0),
    theta_x_limit_rad=st.floats(0.0, 1.5),
    theta_y_limit_rad=st.floats(0.0, 1.5),
    theta_z_min_rad=st.floats(-3.0, 0.0),
    theta_z_max_rad=st.floats(0.0, 5.0),
    max_step_rad=st.floats(0.01, 1.0),
)
angles = st.floats(-50.0, 50.0)
joints = st.builds(Joints, angles, angles, angles)


@st.composite
def inside(draw: st.DrawFn, config: KinematicsConfig) -> Joints:
    return Joints(*(draw(st.floats(low, high)) for low, high in joint_limits(config)))


@settings(max_examples=300, deadline=None)
@given(config=configs, data=st.data(), requested=joints)
def test_clamped_target_is_within_limits_and_rate(
    config: KinematicsConfig, data: st.DataObject, requested: Joints
) -> None:
    current = data.draw(inside(config))
    target, clamped = clamp(current, requested, config)
    assert within_limits(target, config)
    for now, value in zip(current.as_tuple(), target.as_tuple(), strict=True):
        assert abs(value - now) <= config.max_step_rad + 1e-12
    assert clamped is (target != requested)
    # A clamped target is a fixed point: clamping it again changes nothing.
    assert clamp(current, target, config) == (target, False)


@settings(max_examples=300, deadline=None)
@given(config=configs, data=st.data(), action=st.sampled_from(Action))
def test_an_allowed_step_is_sent_unchanged(config: KinematicsConfig, data: st.DataObject, action: Action) -> None:
    current = data.draw(inside(config))
    requested = current + delta(action, config)
    target, clamped = clamp(current, requested, config)
    if within_limits(requested, config) and all(
        abs(r - c) <= config.max_step_rad for r, c in zip(requested.as_tuple(), current.as_tuple(), strict=True)
    ):
        assert (target, clamped) == (requested, False)


@settings(max_examples=300, deadline=None)
@given(config=configs, current=joints, requested=joints)
def test_outside_the_limits_a_joint_never_moves_further_out(
    config: KinematicsConfig, current: Joints, requested: Joints
) -> None:
    target, _ = clamp(current, requested, config)
    for now, value, (low, high) in zip(current.as_tuple(), target.as_tuple(), joint_limits(config), strict=True):
        assert abs(value - now) <= config.max_step_rad + 1e-12
        assert min(low, now) <= value <= max(high, now)
