"""``SimCamera``: the edge's camera interface, rendering the phantom where the simulated drives are.

The camera knows only a pose source: a callable returning the drives' actual joint angles (in the
product, what the simulated CiA 402 drives report over CAN). It re-renders only when that pose has
changed; otherwise it re-emits the cached picture with fresh sensor noise, as a real camera does
at 30 FPS in front of a still scene. The phantom's ground truth for the latest rendered pose is kept
for the simulator's own success checks (``truth``); the edge never sees it.

The drives power up at zero; ``origin`` is where zero sits in the phantom, i.e. where the operator
placed the scope before homing (``for_cart`` draws it as the paper's random start near the papilla).

Wiring: the composition root builds the camera directly, ``SimCamera.for_cart(phantom, cart,
config.camera, seed)``, or registers it under the camera name ``sim`` with ``register(...)`` so that
``edge_agent.camera.open_camera`` finds it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Protocol

import cv2
import numpy as np

from edge_agent.camera import CameraSource, CameraUnavailableError, register_camera_source
from edge_agent.config import CameraConfig
from services.domain import Joints, Stage
from sim.phantom import GroundTruth, Phantom

PoseSource = Callable[[], Joints]


class _Cart(Protocol):
    def joints(self) -> Joints: ...


class SimCamera(CameraSource):
    """Renders ``phantom`` at ``origin + pose_source()``; see the module docstring."""

    def __init__(
        self,
        phantom: Phantom,
        pose_source: PoseSource,
        *,
        origin: Joints | None = None,
        fps: float = 30.0,
        width: int = 640,
        height: int = 480,
        noise_sigma: float = 2.0,
        seed: int = 0,
        pose_tolerance_rad: float = 1e-5,
    ) -> None:
        super().__init__(fps)
        self.phantom, self.pose_source, self.origin = phantom, pose_source, origin or Joints()
        self.width, self.height = width, height
        self.noise_sigma = noise_sigma
        self.pose_tolerance_rad = pose_tolerance_rad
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

    def _open(self) -> None:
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
        if rendered is None or _moved(joints, rendered, self.pose_tolerance_rad):
            self._render(joints)
        assert self._cached is not None
        self._noise_at = (self._noise_at + 1 + int(self._rng.integers(len(self._noise) - 1))) % len(self._noise)
        plus, minus = self._noise[self._noise_at]
        return cv2.subtract(cv2.add(self._cached, plus), minus)

    def _render(self, joints: Joints) -> None:
        view = self.phantom.observe(self.origin + joints)
        image = view.image
        if image.shape[1] != self.width or image.shape[0] != self.height:
            image = cv2.resize(image, (self.width, self.height), interpolation=cv2.INTER_AREA)
        self._cached, self._rendered_at = image, joints
        self.renders += 1
        with self._state_lock:
            self._truth, self._joints = view.truth, joints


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
