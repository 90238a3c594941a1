"""``PhantomEnv``: the simulated phantom as a gymnasium ``Env``, driven through the simulated drives.

The product rule holds here too: the endoscope moves only through the simulated CiA 402 drives over
CAN. The env owns a ``sim.drives.SimulatedCart`` and the edge's own CANopen master
(``edge_agent.motors.CanopenMotorBus``) on a virtual CAN channel of its own (``gym-<uuid>``), and
every ``step(action)``:

1. computes ``target = clamp(setpoint, setpoint + delta(action), kinematics)`` (the edge
   supervisor's gate, ``edge_agent.kinematics``) from the last commanded set-point;
2. sends it with ``send_setpoint`` (four RPDOs; ``stop`` sends nothing);
3. waits until the drives' actual positions (whose angles are ``cart.joints()``) are within
   ``REACHED_TOLERANCE_COUNTS`` encoder counts of the target and have come to rest there (on the
   target count: at once; else still for ``SETTLE_S``), at most ``reach_timeout_s``;
4. renders the phantom where the tip really is for ``origin + cart.joints()`` (the phantom's
   ``TipMechanics``: backlash, slip and the branch taken remember the episode's history), at the
   phantom's time ``step / render_fps`` (its motion and exposure hunting, where it has them).

The drives power up at zero, so ``origin`` is where zero sits in the phantom, as in
``sim.camera.SimCamera.for_cart``: ``reset`` power-cycles the cart (a fresh ``SimulatedCart`` and
master, drives at zero) and draws ``origin = phantom.start_joints(stage, rng)``. The kinematics'
joint limits therefore apply around the start pose, as on the cart after homing.

Spaces: actions ``Discrete(11)`` in the order of ``services.domain.Action`` (``ACTIONS``; 0 is
``left-up``, 10 is ``stop``); ``step`` also takes an ``Action`` or its string (``"forward"``), so
that ``env.step(info["label"])`` runs the oracle. Observations ``Box(0, 255, (480, 640, 3),
uint8)`` in **BGR**, as the edge camera delivers frames (noise-free: the phantom's rendering);
``render()`` returns the same frame as RGB when ``render_mode == "rgb_array"``.

Episodes: ``reset(seed=s)`` renders phantom ``s`` (the anatomy, lighting and appearance of
``Phantom(s, difficulty)``; ``difficulty`` a preset name of sim.difficulty, default ``"default"``)
from a start pose drawn from the env's generator seeded with ``s``; ``reset()``
without a seed draws the next phantom seed from that generator. ``options``: ``stage`` (``Stage``
or its string; kept for later episodes) and ``phantom_seed`` (this phantom, start pose still
from the generator). ``terminated`` is the stage's success criterion
(``GroundTruth.success(stage)``), ``truncated`` is ``max_steps`` actions without success.

Reward, for RL experiments only (the paper's evaluation is the success rate, ``info["success"]``)::

    reward = SUCCESS_REWARD if success  +  WALL_CONTACT_REWARD if wall contact  +  STEP_REWARD
           = +1                          −0.1                                     −0.01

``info``: ``stage``, ``phantom_seed``, ``step``; the ground truth — ``boxes`` (target name →
``(x, y, w, h)`` normalised, or ``None`` when not visible), ``wall_contact``, ``success``,
``entry_reached``, ``calculus_discovered``, ``calculus_centred``, ``region``, ``depth_mm``,
``orifice_distance_mm``, ``calculus_distance_mm``, ``branch``; ``joints`` (the drives' actual angles,
``(θx, θy, θz)`` rad from zero), ``setpoint`` (the last commanded target) and ``clamped`` (the
clamp cut the last request); ``label`` (``Action``: the oracle, ``truth.label(stage)``) and
``label_index`` (its index in the action space).

Exceptions: ``TargetNotReachedError`` (a ``MotorError`` and a ``TimeoutError``) when the drives do not
reach a set-point in time; the master's own ``MotorError``s pass through unchanged; ``ValueError``
for an unknown action or option; ``gymnasium.error.ResetNeeded`` for ``step`` before ``reset``.
After an error from ``step``, ``reset`` before stepping on.

Registration: importing this module registers ``"BiliVLA/Phantom-v0"`` (``register_env``, at most
once); ``gymnasium.make("sim.env:BiliVLA/Phantom-v0")`` imports it on demand.
"""

from __future__ import annotations

import difflib
import threading
import time
import uuid
from typing import Any

import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces

from edge_agent.config import CanConfig, KinematicsConfig
from edge_agent.kinematics import clamp, delta
from edge_agent.motors import CanopenMotorBus, MotorError
from services.cart import joints_to_counts
from services.domain import Action, Joints, Stage
from sim.difficulty import Difficulty, preset
from sim.drives import SimulatedCart
from sim.phantom import GroundTruth, Phantom, PhantomConfig, SimView
from sim.tip import TipMechanics

ENV_ID = "BiliVLA/Phantom-v0"
ACTIONS: tuple[Action, ...] = tuple(Action)
SUCCESS_REWARD = 1.0
WALL_CONTACT_REWARD = -0.1
STEP_REWARD = -0.01
# A drive counts as arrived this close to its target, encoder counts.
REACHED_TOLERANCE_COUNTS = 2
# A full rate-limited step (0.5 rad, ~1300 counts at 50 000 counts/s) takes ~26 ms.
DEFAULT_REACH_TIMEOUT_S = 0.5
# … and has arrived there once it stayed still this long (two SYNC periods); on its target count at once.
SETTLE_S = 0.02
# How long close() waits for the drives' and the master's threads to end.
_THREAD_JOIN_TIMEOUT_S = 2.0

ActionLike = int | np.integer[Any] | str
Observation = np.ndarray


class TargetNotReachedError(MotorError, TimeoutError):
    """The simulated drives did not reach a set-point within the env's reach timeout."""


def to_action(action: ActionLike) -> Action:
    """An index of the action space, an ``Action`` or its string, as an ``Action``. Raises ``ValueError``."""
    if isinstance(action, str):  # Action is a StrEnum: this takes Actions too
        try:
            return Action(action)
        except ValueError:
            close = difflib.get_close_matches(action, [a.value for a in ACTIONS], n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"unknown action {action!r}.{hint}") from None
    if isinstance(action, int | np.integer) and not isinstance(action, bool) and 0 <= action < len(ACTIONS):
        return ACTIONS[int(action)]
    raise ValueError(f"action must be an index 0..{len(ACTIONS) - 1}, an Action or its name, not {action!r}")


class PhantomEnv(gym.Env[Observation, ActionLike]):
    """The simulated ERCP phantom for ``stage``, moved through simulated drives over CAN (module docstring)."""

    # gymnasium reads it from the class; render_fps is the paper's 2 Hz decision rate.
    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 2}  # noqa: RUF012

    def __init__(
        self,
        stage: Stage | str = "entry",
        seed: int | None = None,
        max_steps: int = 50,
        config: PhantomConfig | None = None,
        kinematics: KinematicsConfig | None = None,
        render_mode: str | None = None,
        *,
        reach_timeout_s: float = DEFAULT_REACH_TIMEOUT_S,
        difficulty: str | Difficulty = "default",
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', not {render_mode!r}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, not {max_steps}")
        self.stage = Stage.parse(stage)
        self.difficulty = preset(difficulty)
        self.max_steps = max_steps
        self.config = config or PhantomConfig()
        self.kinematics = kinematics or KinematicsConfig()
        self.render_mode = render_mode
        self.reach_timeout_s = reach_timeout_s
        self.can_config = CanConfig(
            interface="virtual",
            channel=f"gym-{uuid.uuid4().hex}",
            # Drives and master share this Python process: see apps.demo.SIM_CAN_ARGS.
            heartbeat_period_s=0.1,
            sdo_timeout_s=1.0,
        )
        size = (self.config.render.out_height, self.config.render.out_width, 3)
        self.observation_space = spaces.Box(0, 255, size, np.uint8)
        self.action_space = spaces.Discrete(len(ACTIONS))
        self._first_seed = seed
        self._phantom: Phantom | None = None
        self._cart: SimulatedCart | None = None
        self._motors: CanopenMotorBus | None = None
        self._threads: list[threading.Thread] = []
        self._origin = Joints()
        self._setpoint = Joints()
        self._clamped = False
        self._steps = 0
        self._view: SimView | None = None
        self._tip: TipMechanics | None = None

    # -- the drives ----------------------------------------------------------------------------------

    @property
    def cart(self) -> SimulatedCart | None:
        """The simulated drives of the current episode (None before ``reset`` and after ``close``)."""
        return self._cart

    @property
    def phantom(self) -> Phantom | None:
        return self._phantom

    @property
    def origin(self) -> Joints:
        """Where the drives' zero sits in the phantom this episode (the start pose)."""
        return self._origin

    def _power_cycle(self) -> tuple[SimulatedCart, CanopenMotorBus]:
        """Fresh drives at zero and a master that has connected and enabled them. Raises ``MotorError``."""
        self._shut_down()
        before = set(threading.enumerate())
        cart = SimulatedCart(self.can_config)
        motors = CanopenMotorBus(self.can_config)
        self._cart, self._motors = cart, motors
        try:
            cart.start()
            motors.connect()
            motors.enable()
        except BaseException:
            self._threads = _started_since(before)
            self._shut_down()
            raise
        # The drives' motion, both receive threads, SYNC and the heartbeats: close() waits for them.
        self._threads = _started_since(before)
        return cart, motors

    def _shut_down(self) -> None:
        motors, self._motors = self._motors, None
        cart, self._cart = self._cart, None
        threads, self._threads = self._threads, []
        if motors is not None:
            motors.close()  # never raises
        if cart is not None:
            cart.stop()
        # python-can's cyclic senders (SYNC, heartbeats) stop at their next period, unjoined: wait here.
        deadline = time.monotonic() + _THREAD_JOIN_TIMEOUT_S
        for thread in threads:
            thread.join(timeout=max(0.0, deadline - time.monotonic()))

    def _move_to(self, target: Joints) -> Joints:
        """Send ``target`` over CAN and wait until the drives have arrived; returns their actual angles.

        Arrived: every drive exactly on its target count (where the simulated drives end), or within
        ``REACHED_TOLERANCE_COUNTS`` and still for ``SETTLE_S`` (a drive that stops a count short). Never
        on a passing count, so the same actions always render the same views. Raises
        ``TargetNotReachedError`` after ``reach_timeout_s``, and the master's ``MotorError``s.
        """
        cart, motors = self._cart, self._motors
        assert cart is not None and motors is not None
        motors.send_setpoint(target)
        wanted = joints_to_counts(target, cart.config.drives)
        deadline = time.monotonic() + self.reach_timeout_s
        still: tuple[dict[int, int], float] | None = None  # (positions, since when) within the tolerance
        while True:
            now = time.monotonic()
            positions = {node: drive.position_counts for node, drive in cart.drives.items()}
            off = {node: abs(positions[node] - counts) for node, counts in wanted.items()}
            if not any(off.values()):
                return cart.joints()
            if max(off.values()) > REACHED_TOLERANCE_COUNTS:
                still = None
            elif still is None or still[0] != positions:
                still = (positions, now)
            elif now - still[1] >= SETTLE_S:
                return cart.joints()
            if now > deadline:
                raise self._not_reached(target, off)
            time.sleep(0.0005)

    def _not_reached(self, target: Joints, off: dict[int, int]) -> TargetNotReachedError:
        assert self._cart is not None and self._motors is not None
        states = self._motors.drive_states()
        where = ", ".join(
            f"{spec.label} {off[spec.node_id]} counts off ({states.get(spec.node_id, 'UNKNOWN')})"
            for spec in self._cart.config.drives
            if off[spec.node_id]
        )
        return TargetNotReachedError(
            f"the simulated drives did not reach {target} within {self.reach_timeout_s * 1000:.0f} ms: {where}; "
            "check for a quick stop (lost master heartbeat) or a drive fault"
        )

    # -- gymnasium API -------------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Observation, dict[str, Any]]:
        """A new episode: power-cycled drives, a phantom and start pose drawn from ``seed`` (module docstring)."""
        if seed is None:
            seed = self._first_seed  # the constructor's seed, for the first episode only
        self._first_seed = None
        super().reset(seed=seed)
        options = options or {}
        unknown = sorted(set(options) - {"stage", "phantom_seed"})
        if unknown:
            raise ValueError(f"unknown reset options {unknown}: expected 'stage' and 'phantom_seed'")
        if "stage" in options:
            self.stage = Stage.parse(options["stage"])
        phantom_seed = options.get("phantom_seed")
        if phantom_seed is None:
            phantom_seed = seed if seed is not None else int(self.np_random.integers(2**31))
        phantom = self._phantom
        if (
            phantom is None
            or phantom.seed != phantom_seed
            or phantom.config != self.config
            or phantom.difficulty != self.difficulty
        ):
            phantom = self._phantom = Phantom(int(phantom_seed), self.config, self.difficulty)
        self._origin = phantom.start_joints(self.stage, self.np_random)
        cart, _ = self._power_cycle()
        self._setpoint, self._clamped, self._steps = Joints(), False, 0
        joints = cart.joints()
        self._tip = phantom.tip()
        self._view = view = phantom.observe(self._tip.place(self._origin + joints))
        return view.image.copy(), self._info(view.truth, joints)

    def step(self, action: ActionLike) -> tuple[Observation, float, bool, bool, dict[str, Any]]:
        """Move by ``action`` over CAN, render where the drives are; reward and info per the module docstring."""
        move = to_action(action)
        cart, phantom = self._cart, self._phantom
        if cart is None or phantom is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        if move is Action.STOP:
            joints, self._clamped = cart.joints(), False
        else:
            requested = self._setpoint + delta(move, self.kinematics)
            target, self._clamped = clamp(self._setpoint, requested, self.kinematics)
            joints = self._move_to(target)
            self._setpoint = target
        self._steps += 1
        assert self._tip is not None
        t_s = self._steps / float(self.metadata["render_fps"])
        self._view = view = phantom.observe(self._tip.move(self._origin + joints), t_s)
        truth = view.truth
        terminated = truth.success(self.stage)
        truncated = not terminated and self._steps >= self.max_steps
        reward = STEP_REWARD + (WALL_CONTACT_REWARD if truth.wall_contact else 0.0)
        reward += SUCCESS_REWARD if terminated else 0.0
        return view.image.copy(), reward, terminated, truncated, self._info(truth, joints)

    def render(self) -> np.ndarray | None:
        """The latest frame as RGB (``render_mode="rgb_array"``); None otherwise or before ``reset``."""
        if self.render_mode != "rgb_array" or self._view is None:
            return None
        return cv2.cvtColor(self._view.image, cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        """Disable the drives, stop the master and the simulated cart (their threads end). Idempotent."""
        self._shut_down()
        self._view = None

    # -- info ----------------------------------------------------------------------------------------

    def _info(self, truth: GroundTruth, joints: Joints) -> dict[str, Any]:
        label = truth.label(self.stage, self.config.rule).action
        assert self._phantom is not None
        return {
            "stage": self.stage.value,
            "phantom_seed": self._phantom.seed,
            "step": self._steps,
            "boxes": {
                target.value: None if box is None else (box.x, box.y, box.w, box.h)
                for target, box in truth.boxes.items()
            },
            "wall_contact": truth.wall_contact,
            "success": truth.success(self.stage),
            "entry_reached": truth.entry_reached,
            "calculus_discovered": truth.calculus_discovered,
            "calculus_centred": truth.calculus_centred,
            "region": truth.region,
            "depth_mm": truth.depth_mm,
            "orifice_distance_mm": truth.orifice_distance_mm,
            "calculus_distance_mm": truth.calculus_distance_mm,
            "branch": truth.branch,
            "joints": joints.as_tuple(),
            "setpoint": self._setpoint.as_tuple(),
            "clamped": self._clamped,
            "label": label,
            "label_index": ACTIONS.index(label),
        }


def _started_since(before: set[threading.Thread]) -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t not in before and t is not threading.current_thread()]


def register_env() -> None:
    """Register ``ENV_ID`` with gymnasium (``gymnasium.make(ENV_ID)``); a second call does nothing."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="sim.env:PhantomEnv")


register_env()
