"""``reference``: the classical baseline — pixel detectors plus the paper's decision rule. Not BiliVLA.

It grounds the stage's target with hand-made colour and brightness tests and picks the action with
``services.decision_rule.decide``, the same rule the dataset's labels follow (paper Sec. III-B,
eq. 3), so it is the yardstick a learned policy has to beat, and the demo's default:

* wall contact — most of the view saturated warm tissue and smooth (red-out): the paper's safety
  label (``wall``, the whole image, ``backward``, Sec. IV-C);
* papilla — the largest pink region (pinker than the orange duodenal mucosa), orifice included;
* lumen — the largest dark region (the light does not reach far down the duct): the darkest blob;
* calculus — the largest yellow-brown region.

Only pixels are used (OpenCV / NumPy): nothing of the simulator, so it runs on a real endoscope's
frames as well. Every threshold is a field of ``ReferenceParams``; the model digest is the sha256 of
those parameters and the rule's, so a Decision names exactly which baseline made it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from model_server.backends.base import Backend, BackendRequest, BackendResult, ModelInfo
from services.decision_rule import RuleConfig, decide
from services.domain import Box, Target


@dataclass(frozen=True, slots=True)
class ReferenceParams:
    # Width the frame is downscaled to before detection, pixels.
    analysis_width: int = 320
    # Red-out (wall contact): warm hues up to this many degrees, and this far below 360 …
    red_out_hue_max_deg: float = 40.0
    red_out_hue_wrap_deg: float = 20.0
    # … at least this saturated and bright (HSV, 0–1) …
    red_out_min_saturation: float = 0.65
    red_out_min_value: float = 0.25
    # … covering this share of the frame, and smooth there (variance of the Laplacian below this).
    red_out_fraction: float = 0.45
    red_out_max_sharpness: float = 60.0
    # Papilla: pink hues from this many degrees below 360 up to this many above 0 …
    papilla_hue_below_deg: float = 26.0
    papilla_hue_above_deg: float = 3.0
    # … not grey (specular highlights, dark orifice excluded).
    papilla_min_saturation: float = 0.12
    papilla_min_value: float = 0.2
    # Pink regions at least this share of the largest one belong to the papilla too.
    papilla_piece_share: float = 0.25
    # Lumen: brightness (HSV value, 0–1, after a blur) below which the duct counts as the dark lumen.
    lumen_max_value: float = 0.2
    lumen_blur_px: int = 5
    # Calculus: yellow-brown hues (degrees), saturated, and lit.
    calculus_hue_min_deg: float = 24.0
    calculus_hue_max_deg: float = 54.0
    calculus_min_saturation: float = 0.3
    calculus_min_value: float = 0.15
    # Smallest region that counts as a detection, share of the frame.
    min_area_fraction: float = 0.0005


class ReferenceBackend(Backend):
    """The classical baseline (see the module docstring). Never raises for one bad frame."""

    name = "reference"

    def __init__(self, params: ReferenceParams | None = None, rule: RuleConfig | None = None) -> None:
        self.params = params or ReferenceParams()
        self.rule = rule or RuleConfig()
        blob = json.dumps(
            {"params": dataclasses.asdict(self.params), "rule": dataclasses.asdict(self.rule)}, sort_keys=True
        ).encode()
        self._info = ModelInfo(name="reference-detector", version="1", digest=hashlib.sha256(blob).hexdigest())
        self._kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))

    @property
    def model(self) -> ModelInfo:
        return self._info

    def infer_batch(self, requests: Sequence[BackendRequest]) -> list[BackendResult]:
        return [self._infer(r) for r in requests]

    def _infer(self, request: BackendRequest) -> BackendResult:
        image = request.image
        if not (
            isinstance(image, np.ndarray)
            and image.dtype == np.uint8
            and image.ndim == 3
            and image.shape[2] == 3
            and image.shape[0] >= 8
            and image.shape[1] >= 8
        ):
            shape = getattr(image, "shape", None)
            return BackendResult(ok=False, error=f"expected an H×W×3 uint8 BGR image, got {shape}")
        height, width = image.shape[:2]
        small, hsv = self._prepare(image)
        contact = self.wall_contact(small, hsv)
        box = None if contact else self.detect(request.stage.target, small, hsv)
        decision = decide(request.stage, box, wall_contact=contact, width=width, height=height, config=self.rule)
        b = decision.box
        raw = json.dumps(
            {
                "target": decision.target.value,
                "box": [round(v, 4) for v in (b.x, b.y, b.w, b.h)],
                "action": decision.action.value,
            }
        )
        return BackendResult(ok=True, target=decision.target, box=decision.box, action=decision.action, raw_output=raw)

    def _prepare(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h, w = image.shape[:2]
        width = min(self.params.analysis_width, w)
        small = cv2.resize(image, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
        return small, cv2.cvtColor(small, cv2.COLOR_BGR2HSV)

    def locate(self, target: Target, image: np.ndarray) -> Box | None:
        """The box of ``target`` in a BGR frame (None: not found), wall contact not considered."""
        small, hsv = self._prepare(image)
        return self.detect(target, small, hsv)

    def wall_contact(self, small: np.ndarray, hsv: np.ndarray) -> bool:
        p = self.params
        mask = _hue_band(hsv[..., 0], -p.red_out_hue_wrap_deg, p.red_out_hue_max_deg)
        mask &= (hsv[..., 1] >= p.red_out_min_saturation * 255) & (hsv[..., 2] >= p.red_out_min_value * 255)
        if np.count_nonzero(mask) < p.red_out_fraction * mask.size:
            return False
        inner = cv2.erode(mask.astype(np.uint8), self._kernel)
        laplacian = cv2.Laplacian(cv2.cvtColor(small, cv2.COLOR_BGR2GRAY), cv2.CV_32F)
        _, std = cv2.meanStdDev(laplacian, mask=inner if cv2.countNonZero(inner) else mask.astype(np.uint8))
        return float(std[0, 0]) ** 2 < p.red_out_max_sharpness

    def detect(self, target: Target, small: np.ndarray, hsv: np.ndarray) -> Box | None:
        p = self.params
        hue, sat, val = hsv[..., 0], hsv[..., 1], hsv[..., 2]
        if target is Target.PAPILLA:
            mask = _hue_band(hue, -p.papilla_hue_below_deg, p.papilla_hue_above_deg)
            mask &= (sat >= p.papilla_min_saturation * 255) & (val >= p.papilla_min_value * 255)
            closing = cv2.MORPH_CLOSE  # bridge the highlights and the orifice inside the papilla
        elif target is Target.LUMEN:
            blurred = cv2.GaussianBlur(val, (0, 0), p.lumen_blur_px / 2.0)
            mask = blurred < p.lumen_max_value * 255
            closing = cv2.MORPH_OPEN
        elif target is Target.CALCULUS:
            mask = _hue_band(hue, p.calculus_hue_min_deg, p.calculus_hue_max_deg)
            mask &= (sat >= p.calculus_min_saturation * 255) & (val >= p.calculus_min_value * 255)
            closing = cv2.MORPH_OPEN  # drop isolated yellowish pixels
        else:
            return None
        cleaned = cv2.morphologyEx(mask.astype(np.uint8), closing, self._kernel)
        # Near the orifice the papilla is a ring cut by the frame's edges: take all its big pieces.
        share = p.papilla_piece_share if target is Target.PAPILLA else 1.0
        return _largest_box(cleaned, p.min_area_fraction, share)


def _hue_band(hue: np.ndarray, low_deg: float, high_deg: float) -> np.ndarray:
    """Pixels whose hue (OpenCV: degrees / 2) lies in [low, high] degrees; low may be negative (wraps)."""
    low, high = low_deg / 2.0, high_deg / 2.0
    if low >= 0:
        return (hue >= low) & (hue <= high)
    return (hue >= 180 + low) | (hue <= high)


def _largest_box(mask: np.ndarray, min_area_fraction: float, share: float = 1.0) -> Box | None:
    """Box of the largest 8-connected region, grown to every region at least ``share`` of its area."""
    count, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if count <= 1:
        return None
    areas = stats[1:, cv2.CC_STAT_AREA]
    largest = int(areas.max())
    if largest < min_area_fraction * mask.size:
        return None
    pieces = stats[1:][areas >= share * largest]
    x0, y0 = int(pieces[:, 0].min()), int(pieces[:, 1].min())
    x1 = int((pieces[:, 0] + pieces[:, 2]).max())
    y1 = int((pieces[:, 1] + pieces[:, 3]).max())
    height, width = mask.shape
    return Box(x0 / width, y0 / height, (x1 - x0) / width, (y1 - y0) / height)


__all__ = ["ReferenceBackend", "ReferenceParams"]
