"""``sim.env.PhantomEnv``: gymnasium's API, determinism, the oracle, and motion only over CAN.

Every env here runs the real stack: a ``SimulatedCart`` and the edge's ``CanopenMotorBus`` on a
virtual CAN channel of its own, so each test closes its envs (the ``make_env`` fixture) and carries
a timeout.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import warnings
from collections.abc import Callable, Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from edge_agent.config import KinematicsConfig
from services.cart import counts_to_joints, joints_to_counts
from services.domain import Action, Joints, Stage
from sim.env import (
    ACTIONS,
    ENV_ID,
    STEP_REWARD,
    SUCCESS_REWARD,
    WALL_CONTACT_REWARD,
    PhantomEnv,
    TargetNotReachedError,
    register_env,
)

MakeEnv = Callable[..., PhantomEnv]
# A fixed action sequence with bends, insertion, a stop and a retreat.
SCRIPT = ["right", "up", "forward", "stop", "left-down", "forward", "backward", "right-up"]


@pytest.fixture
def make_env() -> Iterator[MakeEnv]:
    envs: list[PhantomEnv] = []

    def make(*args: Any, **kwargs: Any) -> PhantomEnv:
        kwargs.setdefault("difficulty", "easy")  # the phantom these tests' views and moves were made on
        env = PhantomEnv(*args, **kwargs)
        envs.append(env)
        return env

    try:
        yield make
    finally:
        for env in envs:
            env.close()


def drive_joints(env: PhantomEnv) -> tuple[float, float, float]:
    """The joint angles of the drives' own positions (what the simulated tip is at)."""
    cart = env.cart
    assert cart is not None
    counts = {node: drive.position_counts for node, drive in cart.drives.items()}
    return counts_to_joints(counts, cart.config.drives).as_tuple()


@pytest.mark.timeout(120)
def test_gymnasium_env_checker_passes() -> None:
    env = gym.make(ENV_ID, render_mode="rgb_array").unwrapped
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # gymnasium's checker reports most findings as warnings
            check_env(env)
    finally:
        env.close()


@pytest.mark.timeout(120)
def test_spaces_are_the_paper_actions_and_bgr_frames(make_env: MakeEnv) -> None:
    env = make_env(seed=1)
    assert env.action_space == gym.spaces.Discrete(11)
    assert tuple(Action) == ACTIONS and ACTIONS[0] is Action.LEFT_UP and ACTIONS[10] is Action.STOP
    assert env.observation_space == gym.spaces.Box(0, 255, (480, 640, 3), np.uint8)
    obs, info = env.reset()
    assert obs in env.observation_space
    phantom = env.phantom
    assert phantom is not None
    assert np.array_equal(obs, phantom.observe(env.origin).image), "BGR, as the phantom (and the edge camera)"
    assert info["joints"] == (0.0, 0.0, 0.0), "the drives power up at zero"
    assert info["stage"] == "entry" and info["step"] == 0
    assert set(info["boxes"]) == {"papilla", "lumen", "calculus", "wall"}
    assert ACTIONS[info["label_index"]] is info["label"]


@pytest.mark.timeout(120)
def test_same_seed_same_first_view_and_trajectory(make_env: MakeEnv) -> None:
    def episode(env: PhantomEnv) -> tuple[list[np.ndarray], list[dict[str, Any]], list[float]]:
        obs, info = env.reset()
        frames, infos, rewards = [obs], [info], []
        for action in SCRIPT:
            obs, reward, _, _, info = env.step(action)
            frames.append(obs)
            infos.append(info)
            rewards.append(reward)
        return frames, infos, rewards

    frames_a, infos_a, rewards_a = episode(make_env("lumen", seed=7))
    frames_b, infos_b, rewards_b = episode(make_env("lumen", seed=7))
    assert np.array_equal(frames_a[0], frames_b[0])
    assert infos_a == infos_b
    assert rewards_a == rewards_b
    assert all(np.array_equal(a, b) for a, b in zip(frames_a, frames_b, strict=True))
    assert len({info["joints"] for info in infos_a}) > 4, "the script moved the scope"

    other, _ = make_env("lumen", seed=8).reset()
    assert not np.array_equal(other, frames_a[0]), "another seed, another phantom"


@pytest.mark.timeout(120)
def test_reset_seed_overrides_and_unseeded_resets_draw_new_phantoms(make_env: MakeEnv) -> None:
    env = make_env(seed=3)
    _, first = env.reset()
    assert first["phantom_seed"] == 3
    _, second = env.reset()
    _, again = env.reset(seed=3)
    assert again == first
    assert second["phantom_seed"] != 3
    _, chosen = env.reset(options={"phantom_seed": 5, "stage": "calculus"})
    assert chosen["phantom_seed"] == 5 and chosen["stage"] == "calculus"
    _, kept = env.reset()
    assert kept["stage"] == "calculus", "the stage option holds for later episodes"
    with pytest.raises(ValueError, match="Did you mean 'lumen'"):
        env.reset(options={"stage": "lumne"})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"stages": "lumen"})


@pytest.mark.timeout(120)
@pytest.mark.parametrize("stage", list(Stage))
def test_oracle_succeeds_within_50_steps(make_env: MakeEnv, stage: Stage) -> None:
    env = make_env(stage)
    for seed in (0, 1, 2):
        _, info = env.reset(seed=seed)
        terminated = truncated = False
        while not (terminated or truncated):
            _, reward, terminated, truncated, info = env.step(info["label"])
            expected = STEP_REWARD + WALL_CONTACT_REWARD * info["wall_contact"] + SUCCESS_REWARD * info["success"]
            assert reward == pytest.approx(expected)
        assert terminated and info["success"], f"{stage.label}, phantom {seed}: no success in {info['step']} steps"
        assert info["step"] <= 50
        assert reward == pytest.approx(SUCCESS_REWARD + STEP_REWARD + WALL_CONTACT_REWARD * info["wall_contact"])


@pytest.mark.timeout(120)
def test_every_motion_goes_over_can(make_env: MakeEnv) -> None:
    # A tight bend limit, so that the script also meets the clamp.
    env = make_env("entry", seed=4, kinematics=KinematicsConfig(theta_x_limit_rad=0.1))
    env.reset()
    cart = env.cart
    assert cart is not None
    phantom = env.phantom
    assert phantom is not None
    node_ids = sorted(spec.node_id for spec in cart.config.drives)
    clamps = []
    for action in [*SCRIPT, "right", "right", "right"]:
        logged = len(cart.setpoint_log)
        obs, _, _, _, info = env.step(action)
        new = cart.setpoint_log[logged:]
        if action == "stop":
            assert new == [], "stop sends nothing"
        else:
            assert sorted(r.node_id for r in new) == node_ids, f"{action}: one set-point per drive"
            expected = joints_to_counts(Joints(*info["setpoint"]), cart.config.drives)
            assert {r.node_id: r.target_counts for r in new} == expected
        assert info["joints"] == drive_joints(env) == cart.joints().as_tuple()
        assert np.array_equal(obs, phantom.observe(env.origin + cart.joints()).image), "rendered where the drives are"
        clamps.append(info["clamped"])
    assert info["setpoint"][0] == pytest.approx(0.1), "held at the bend limit"
    assert clamps[-1] and not clamps[0]


@pytest.mark.timeout(120)
def test_actions_by_index_numpy_enum_or_name_move_alike(make_env: MakeEnv) -> None:
    joints = []
    for action in (8, np.int64(8), Action.FORWARD, "forward"):
        env = make_env(seed=2)
        env.reset()
        joints.append(env.step(action)[4]["joints"])
    assert len(set(joints)) == 1 and joints[0][2] > 0.3
    with pytest.raises(ValueError, match="Did you mean 'forward'"):
        env.step("forwrd")
    with pytest.raises(ValueError, match=r"index 0\.\.10"):
        env.step(11)


@pytest.mark.timeout(120)
def test_truncated_after_max_steps(make_env: MakeEnv) -> None:
    env = make_env(seed=0, max_steps=3)
    env.reset()
    outcomes = [env.step("stop")[2:4] for _ in range(3)]
    assert outcomes == [(False, False), (False, False), (False, True)]


@pytest.mark.timeout(120)
def test_render_returns_the_frame_as_rgb(make_env: MakeEnv) -> None:
    env = make_env(seed=6, render_mode="rgb_array")
    assert env.render() is None, "nothing before reset"
    obs, _ = env.reset()
    frame = env.render()
    assert frame is not None and np.array_equal(frame, obs[..., ::-1])
    plain = make_env(seed=6)
    plain.reset()
    assert plain.render() is None
    with pytest.raises(ValueError, match="render_mode"):
        PhantomEnv(render_mode="human")


@pytest.mark.timeout(120)
def test_drives_that_do_not_arrive_raise_a_clear_error(make_env: MakeEnv) -> None:
    # A forward step is ~1000 counts: at 50 000 counts/s no drive gets there in a millisecond.
    env = make_env(seed=0, reach_timeout_s=0.001)
    env.reset()
    with pytest.raises(TargetNotReachedError, match=r"did not reach .*node 3 \(roller a\)"):
        env.step("forward")


@pytest.mark.timeout(120)
def test_close_twice_is_safe_and_leaves_no_threads() -> None:
    before = set(threading.enumerate())
    env = PhantomEnv(seed=1)
    with pytest.raises(gym.error.ResetNeeded):
        env.step("forward")
    env.reset()
    env.reset()  # a second episode: the first one's drives and master are gone
    env.step("forward")
    channel = env.can_config.channel
    running = [t.name for t in threading.enumerate() if t not in before]
    assert "sim-drives" in running and any(channel in name for name in running)
    env.close()
    env.close()
    left = [t.name for t in threading.enumerate() if t not in before]
    assert left == [], f"threads left after close(): {left}"
    with pytest.raises(gym.error.ResetNeeded):
        env.step("forward")


@pytest.mark.timeout(120)
def test_registered_once_and_only_by_importing_sim_env() -> None:
    register_env()
    register_env()
    env = gym.make(ENV_ID, stage="lumen", seed=2)
    try:
        _, info = env.reset()
        assert info["stage"] == "lumen"
    finally:
        env.close()
    probe = (
        "import gymnasium, sim.phantom, sim.drives, sim.camera\n"
        f"assert {ENV_ID!r} not in gymnasium.registry\n"
        f"gymnasium.make('sim.env:{ENV_ID}').close()\n"
    )
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
