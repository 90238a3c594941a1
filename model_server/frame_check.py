"""The one input check every front end (Zenoh and HTTP) runs on a frame before it reaches the engine.

A frame must be a JPEG (by its magic bytes, whatever the sender calls it), at most ``max_bytes`` long,
and its frame header must declare at least 1×1 and at most ``max_pixels`` pixels; the header is read
without decoding, so a decompression bomb (657 bytes declaring 20000×20000, which kept the engine's
only worker busy for 11–21 s and 2.45 GB) is refused in microseconds. A JPEG without its end-of-image
marker (cut off in transit) is refused too: the decoder would otherwise make a half-grey image of it.

``check_frame`` raises ``FrameRefused``, whose message names the limit; ``too_large`` tells the byte
and pixel limits (HTTP 413) from a frame that is not a usable JPEG at all (HTTP 400). Over Zenoh the
engine answers it as ``DECISION_BAD_REQUEST`` at once.
"""

from __future__ import annotations

from dataclasses import dataclass

# Markers of the JPEG frame header (SOF0–SOF15 less DHT, JPG and DAC) and those without a length field.
_SOF_MARKERS = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})
_STANDALONE_MARKERS = frozenset({0x01, *range(0xD0, 0xD8)})


@dataclass(frozen=True, slots=True)
class FrameLimits:
    """What a server accepts (``ServerConfig.max_frame_bytes`` / ``max_frame_pixels``)."""

    max_bytes: int = 4 * 1024 * 1024
    max_pixels: int = 4096 * 4096


class FrameRefused(ValueError):
    """The frame is not one the server decodes; the message says why and names the limit."""

    def __init__(self, message: str, too_large: bool = False) -> None:
        super().__init__(message)
        self.too_large = too_large


def jpeg_frame_size(jpeg: bytes) -> tuple[int, int]:
    """(width, height) as the JPEG's frame header declares them, read without decoding.

    Raises ``FrameRefused`` for anything that is not a JPEG or whose header is cut short."""
    if jpeg.startswith(b"\x89PNG"):
        raise FrameRefused("the image is a PNG: send the frame as a JPEG")
    if not jpeg.startswith(b"\xff\xd8"):
        raise FrameRefused("the image is not a JPEG: it does not start with the JPEG start-of-image marker")
    pos = 2
    while pos + 4 <= len(jpeg):
        if jpeg[pos] != 0xFF:
            raise FrameRefused(f"the JPEG header is corrupt: no segment marker at byte {pos}")
        marker = jpeg[pos + 1]
        if marker == 0xFF:  # fill byte before a marker
            pos += 1
            continue
        if marker in _STANDALONE_MARKERS:
            pos += 2
            continue
        if marker in (0xD8, 0xD9, 0xDA):
            raise FrameRefused("the JPEG is corrupt: its image data starts before its frame header")
        length = int.from_bytes(jpeg[pos + 2 : pos + 4], "big")
        if length < 2:
            raise FrameRefused(f"the JPEG header is corrupt: a segment of length {length} at byte {pos}")
        if marker in _SOF_MARKERS and pos + 9 <= len(jpeg):
            height = int.from_bytes(jpeg[pos + 5 : pos + 7], "big")
            width = int.from_bytes(jpeg[pos + 7 : pos + 9], "big")
            return width, height
        pos += 2 + length
    raise FrameRefused("the JPEG is truncated: it ends before its frame header")


def check_frame(jpeg: bytes, limits: FrameLimits) -> tuple[int, int]:
    """Refuse, before decoding, what would waste the engine's worker; returns the declared (width, height).

    Raises ``FrameRefused``: empty, over ``limits.max_bytes``, not a JPEG, no pixels, over
    ``limits.max_pixels``, or cut off."""
    if not jpeg:
        raise FrameRefused("the image is empty")
    if len(jpeg) > limits.max_bytes:
        raise FrameRefused(
            f"the image is {len(jpeg)} bytes, more than the {limits.max_bytes} bytes this server accepts "
            "(max_frame_bytes)",
            too_large=True,
        )
    width, height = jpeg_frame_size(jpeg)
    if width == 0 or height == 0:
        raise FrameRefused(f"the JPEG declares a {width}×{height} frame: it has no pixels")
    if width * height > limits.max_pixels:
        raise FrameRefused(
            f"the JPEG declares {width}×{height} pixels, more than the {limits.max_pixels} this server decodes "
            "(max_frame_pixels): send the endoscope frame at its native size",
            too_large=True,
        )
    # Padding after the end-of-image marker (zeros, 0xFF) is tolerated; a missing marker is not.
    if not jpeg.rstrip(b"\x00\xff").endswith(b"\xff\xd9"):
        raise FrameRefused("the JPEG is truncated: it has no end-of-image marker (was the frame cut off?)")
    return width, height
