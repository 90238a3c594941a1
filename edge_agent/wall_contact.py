"""The edge's own wall-contact detector: model-independent, pixels only, at camera rate.

Tissue pressed against the lens of an endoscope looks the same on every scope: the light passes
through it and floods the view with one saturated warm colour ("red-out"; a stone on the lens glows
brown-orange), and the view is out of focus, without the vessels, folds and highlights of a normal
picture. So a frame is in wall contact when

* at least ``red_fraction`` of it is saturated, reasonably bright, warm-hued (red to orange), and
* that part of it is smooth: the variance of its Laplacian is below ``max_sharpness``.

Mucosa seen from a normal distance is less saturated, textured and broken up by the dark lumen, so
it fails one test or the other. The frame is downscaled first (the decision needs no detail and it
must take well under 3 ms per 640×480 frame). Nothing here knows about the simulator or the model.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from edge_agent.config import WallDetectorConfig


@dataclass(frozen=True, slots=True)
class WallContactScore:
    red_fraction: float  # share of the frame that is saturated warm tissue
    sharpness: float  # variance of the Laplacian over that share (grey levels²)
    contact: bool


class WallContactDetector:
    """``detector(image_bgr) -> bool``; ``detector.score(image_bgr)`` gives the measurements too."""

    def __init__(self, config: WallDetectorConfig | None = None) -> None:
        self.config = config = config or WallDetectorConfig()
        hue = config.warm_hue_max_deg / 2.0  # OpenCV hue is degrees / 2
        self._low = (np.array([0, 0, 0], np.uint8), np.array([hue, 255, 255], np.uint8))
        self._wrap = np.array([180 - config.red_hue_wrap_deg / 2.0, 0, 0], np.uint8)
        self._min_s = round(config.min_saturation * 255)
        self._min_v = round(config.min_value * 255)
        self._kernel = np.ones((3, 3), np.uint8)

    def __call__(self, image_bgr: np.ndarray) -> bool:
        return self.score(image_bgr).contact

    def score(self, image_bgr: np.ndarray) -> WallContactScore:
        cfg = self.config
        h, w = image_bgr.shape[:2]
        width = min(cfg.analysis_width, w)
        small = cv2.resize(image_bgr, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
        hsv = cv2.cvtColor(small, cv2.COLOR_BGR2HSV)
        hue, sat, val = cv2.split(hsv)
        warm = cv2.bitwise_or(cv2.inRange(hue, 0, int(self._low[1][0])), cv2.inRange(hue, int(self._wrap[0]), 180))
        strong = cv2.bitwise_and(cv2.inRange(sat, self._min_s, 255), cv2.inRange(val, self._min_v, 255))
        mask = cv2.bitwise_and(warm, strong)
        fraction = cv2.countNonZero(mask) / mask.size
        if fraction < cfg.red_fraction:
            return WallContactScore(fraction, float("nan"), False)
        # Sharpness inside the red-out only (its border with the rest of the view is an edge).
        inner = cv2.erode(mask, self._kernel, iterations=2)
        if cv2.countNonZero(inner) == 0:
            inner = mask
        laplacian = cv2.Laplacian(cv2.cvtColor(small, cv2.COLOR_BGR2GRAY), cv2.CV_32F)
        _, std = cv2.meanStdDev(laplacian, mask=inner)
        sharpness = float(std[0, 0]) ** 2
        return WallContactScore(fraction, sharpness, sharpness < cfg.max_sharpness)
