"""``SimCamera``: the edge's camera interface, rendering the phantom where the simulated drives are.

The camera knows only a pose source: a callable returning the drives' actual joint angles (in the
product, what the simulated CiA 402 drives report over CAN). The phantom's ``TipMechanics`` turn
them into where the tip really is (backlash, roller slip, the branch taken: the drives report what
they were told, the tip does not quite do it). The camera re-renders when that placement has
changed, and where the phantom moves or its exposure hunts (``Conditions.time_varying``) when the
phantom's clock has moved on by ``motion_step_s``; otherwise it re-emits the cached picture with
fresh sensor noise (the phantom's ``noise_sigma``), as a real camera does at 30 FPS in front of a
still scene. A move between two renders smears the picture (motion blur) by what the view moved.

The phantom's ground truth of the latest rendered view is kept (``truth``) for the simulator's own
success checks and for ``bilivla sim``, which keeps each frame's by its ring frame id (``apps.sim``);
the edge never sees it.

The drives power up at zero; ``origin`` is where zero sits in the phantom, i.e. where the operator
placed the scope before homing (``for_cart`` draws it as the paper's random start near the papilla).

Wiring: the composition root builds the camera directly, ``SimCamera.for_cart(phantom, cart,
config.camera, seed)``, or registers it under the camera name ``sim`` with ``register(...)`` so that
``edge_agent.camera.open_camera`` finds it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Protocol

import cv2
import numpy as np

from edge_agent.camera import CameraSource, CameraUnavailableError, register_camera_source
from edge_agent.config import CameraConfig
from services.domain import Joints, Stage
from sim.anatomy import Pose
from sim.phantom import GroundTruth, Phantom
from sim.tip import TipPlacement

PoseSource = Callable[[], Joints]


class _Cart(Protocol):
    def joints(self) -> Joints: ...


class SimCamera(CameraSource):
    """Renders ``phantom`` at ``origin + pose_source()``; see the module docstring."""

    # A frame is stamped when the drives' positions were read for it, the moment its picture shows (a
    # real camera's exposure), not at the end of its render (10-15 ms on an idle core, far more on a
    # loaded one): stamped after it, a frame would pass for newer than what it shows.
    stamp_before_grab = True

    def __init__(
        self,
        phantom: Phantom,
        pose_source: PoseSource,
        *,
        origin: Joints | None = None,
        fps: float = 30.0,
        width: int = 640,
        height: int = 480,
        noise_sigma: float | None = None,
        seed: int = 0,
        pose_tolerance_rad: float = 1e-5,
        motion_step_s: float = 0.1,
    ) -> None:
        super().__init__(fps)
        self.phantom, self.pose_source, self.origin = phantom, pose_source, origin or Joints()
        self.width, self.height = width, height
        self.noise_sigma = phantom.conditions.image.noise_sigma if noise_sigma is None else noise_sigma
        self.pose_tolerance_rad = pose_tolerance_rad
        # The phantom's clock is sampled in steps of this (its motion is slow; each step re-renders).
        self.motion_step_s = motion_step_s
        self._tip = phantom.tip()
        self._placement: TipPlacement | None = None
        self._clock0 = time.monotonic()
        self._rendered_t: float | None = None
        self._rendered_pose: tuple[np.ndarray, np.ndarray] | None = None
        self._rng = np.random.default_rng(seed)
        self._noise: list[tuple[np.ndarray, np.ndarray]] = []
        self._noise_at = 0
        self._cached: np.ndarray | None = None
        self._rendered_at: Joints | None = None
        self._truth: GroundTruth | None = None
        self._joints: Joints | None = None
        self._state_lock = threading.Lock()
        self.renders = 0  # how many times the phantom was rendered (the rest were re-emitted)

    @classmethod
    def for_cart(
        cls,
        phantom: Phantom,
        cart: _Cart,
        config: CameraConfig,
        seed: int = 0,
        start: Stage = Stage.ENTRY_NAVIGATION,
        start_seed: int | None = None,
    ) -> SimCamera:
        """A camera on ``cart``'s drives, whose zero is homed at a random start pose of ``start`` drawn
        from ``start_seed`` (default: ``seed``, which also seeds the sensor noise)."""
        origin = phantom.start_joints(start, np.random.default_rng(seed if start_seed is None else start_seed))
        return cls(
            phantom, cart.joints, origin=origin, fps=config.fps, width=config.width, height=config.height, seed=seed
        )

    @property
    def truth(self) -> GroundTruth | None:
        """Ground truth of the latest rendered view (None before the first frame)."""
        with self._state_lock:
            return self._truth

    def pose(self) -> Joints:
        """The drives' joint angles the latest frame was rendered for (zero before the first frame)."""
        with self._state_lock:
            return self._joints if self._joints is not None else Joints()

    @property
    def placement(self) -> TipPlacement | None:
        """Where the tip really was for the latest frame (None before the first frame)."""
        with self._state_lock:
            return self._placement

    def _open(self) -> None:
        self._clock0 = time.monotonic()
        # A small bank of noise frames, cycled at random but never the same twice in a row: fresh-looking
        # noise for two saturating adds.
        for _ in range(8):
            noise = self._rng.normal(0.0, self.noise_sigma, (self.height, self.width, 3))
            self._noise.append((np.clip(noise, 0, 255).astype(np.uint8), np.clip(-noise, 0, 255).astype(np.uint8)))
        try:
            self._render(self.pose_source())
        except Exception as exc:  # the pose source is the drives: say so
            raise CameraUnavailableError(f"simulated camera: cannot read the drives' positions ({exc})") from exc

    def _grab(self) -> np.ndarray | None:
        joints = self.pose_source()
        rendered = self._rendered_at
        t_s = self._phantom_time()
        if (
            rendered is None
            or _moved(joints, rendered, self.pose_tolerance_rad)
            or (self.phantom.conditions.time_varying and t_s != self._rendered_t)
        ):
            self._render(joints, t_s)
        assert self._cached is not None
        self._noise_at = (self._noise_at + 1 + int(self._rng.integers(len(self._noise) - 1))) % len(self._noise)
        plus, minus = self._noise[self._noise_at]
        return cv2.subtract(cv2.add(self._cached, plus), minus)

    def _phantom_time(self) -> float:
        """Seconds since the camera opened, in steps of ``motion_step_s``."""
        elapsed = time.monotonic() - self._clock0
        return round(elapsed / self.motion_step_s) * self.motion_step_s if self.motion_step_s > 0 else elapsed

    def _render(self, joints: Joints, t_s: float = 0.0) -> None:
        commanded = self.origin + joints
        placement = self._tip.move(commanded) if self._placement is not None else self._tip.place(commanded)
        pose = self.phantom.pose(placement, t_s)
        view = self.phantom.observe(placement, t_s, self._smear(pose, t_s))
        image = view.image
        if image.shape[1] != self.width or image.shape[0] != self.height:
            image = cv2.resize(image, (self.width, self.height), interpolation=cv2.INTER_AREA)
        self._cached, self._rendered_at, self._rendered_t = image, joints, t_s
        self._rendered_pose = (pose.position, pose.rotation)
        self.renders += 1
        with self._state_lock:
            self._truth, self._joints, self._placement = view.truth, joints, placement

    def _smear(self, pose: Pose, t_s: float) -> tuple[float, float]:
        """How far the picture moved during the exposure since the last render (motion blur): the
        view axis' turn and the lens' sideways travel at 20 mm, scaled to the exposure time."""
        blur_s = self.phantom.conditions.image.motion_blur_s
        previous, since = self._rendered_pose, self._rendered_t
        if not blur_s or previous is None or since is None:
            return (0.0, 0.0)
        position, rotation = pose.position, pose.rotation
        dt = max(t_s - since, 1.0 / self.fps)
        turn = rotation.T @ previous[1][:, 2]  # where the old view axis points now, camera frame
        moved = rotation.T @ (position - previous[0])
        focal = self.phantom.config.scope.focal_px
        dx = focal * (-float(turn[0]) + float(moved[0]) / 20.0)
        dy = focal * (-float(turn[1]) + float(moved[1]) / 20.0)
        share = min(blur_s / dt, 1.0)
        return (dx * share, dy * share)


def sensor_noise(image: np.ndarray, rng: np.random.Generator, sigma: float = 2.0) -> np.ndarray:
    """``image`` with fresh Gaussian sensor noise (grey levels), as the camera emits it."""
    noise = rng.normal(0.0, sigma, image.shape)
    return np.clip(image + noise, 0, 255).astype(np.uint8)


def _moved(a: Joints, b: Joints, tolerance: float) -> bool:
    return any(abs(x - y) > tolerance for x, y in zip(a.as_tuple(), b.as_tuple(), strict=True))


def register(phantom: Phantom, pose_source: PoseSource, origin: Joints | None = None, seed: int = 0) -> None:
    """Register camera source ``sim``: ``open_camera`` then builds a SimCamera from ``CameraConfig``."""

    def factory(config: CameraConfig) -> CameraSource:
        return SimCamera(
            phantom, pose_source, origin=origin, fps=config.fps, width=config.width, height=config.height, seed=seed
        )

    register_camera_source("sim", factory)
