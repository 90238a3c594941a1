"""JPEG encoding of endoscope frames with OpenCV (quality configurable, 640×480 by default)."""

from __future__ import annotations

import cv2
import numpy as np


class CodecError(ValueError):
    """A frame could not be encoded or a payload is not a JPEG image."""


def encode_jpeg(image: np.ndarray, quality: int = 85) -> bytes:
    """BGR uint8 H×W×3 → JPEG bytes. Raises ``CodecError``."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise CodecError(f"expected an H×W×3 uint8 BGR frame, got {image.dtype} {image.shape}")
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise CodecError("OpenCV could not encode the frame as JPEG")
    return buf.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG bytes → BGR uint8 H×W×3. Raises ``CodecError`` for anything that is not a JPEG image."""
    if not data:
        raise CodecError("empty image payload")
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise CodecError(f"payload of {len(data)} bytes is not a decodable JPEG image")
    return image
