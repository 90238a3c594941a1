"""The paper's Fig. 5 overlays on an endoscope frame: the grounded box with its category, the bending
arrow, and the axial circle (green forward, yellow stop, red backward), plus a clear mark when the
supervisor overrode the model. Used by the demo's GIF and the operator console.
"""

from __future__ import annotations

import cv2
import numpy as np

from services.domain import Action, Box, FallbackReason

GREEN = (60, 200, 60)
YELLOW = (0, 215, 255)
RED = (40, 40, 230)
WHITE = (255, 255, 255)
ARROW = (0, 230, 255)

_AXIAL = {Action.FORWARD: GREEN, Action.STOP: YELLOW, Action.BACKWARD: RED}


def draw_decision(
    image: np.ndarray,
    box: Box | None,
    category: str,
    action: Action | None,
    override: FallbackReason | None = None,
    caption: str = "",
) -> np.ndarray:
    """A copy of ``image`` (BGR) with the overlays drawn on it."""
    out = image.copy()
    h, w = out.shape[:2]
    scale = w / 640.0
    thick = max(1, round(2 * scale))
    if box is not None:
        x0, y0 = int(box.x * w), int(box.y * h)
        x1, y1 = int((box.x + box.w) * w), int((box.y + box.h) * h)
        cv2.rectangle(out, (x0, y0), (x1 - 1, y1 - 1), GREEN, thick)
        cv2.putText(
            out,
            category,
            (x0 + 4, max(14, y0 - 6) if y0 > 16 else y0 + int(18 * scale)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.6 * scale,
            GREEN,
            thick,
            cv2.LINE_AA,
        )
    centre = (w // 2, h // 2)
    if action is not None:
        bx, by = action.bend_direction
        if (bx, by) != (0, 0):
            length = int(70 * scale)
            norm = (bx * bx + by * by) ** 0.5
            tip = (int(centre[0] + bx / norm * length), int(centre[1] + by / norm * length))
            cv2.arrowedLine(out, centre, tip, ARROW, thick + 1, cv2.LINE_AA, tipLength=0.3)
        colour = _AXIAL.get(action)
        if colour is not None:
            cv2.circle(out, (int(w - 34 * scale), int(34 * scale)), int(18 * scale), colour, -1, cv2.LINE_AA)
            cv2.circle(out, (int(w - 34 * scale), int(34 * scale)), int(18 * scale), WHITE, 1, cv2.LINE_AA)
    if override is not None:
        label = f"SUPERVISOR: {override.value.replace('_', ' ')}"
        cv2.rectangle(out, (0, h - int(30 * scale)), (w, h), RED, -1)
        cv2.putText(
            out,
            label,
            (int(8 * scale), h - int(9 * scale)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.6 * scale,
            WHITE,
            thick,
            cv2.LINE_AA,
        )
    if caption:
        cv2.putText(
            out,
            caption,
            (int(8 * scale), int(22 * scale)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.55 * scale,
            WHITE,
            thick,
            cv2.LINE_AA,
        )
    return out
