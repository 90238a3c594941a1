"""``bilivla capture``: the cart's capture device into the shared-memory frame ring the edge reads.

The real-capture twin of the simulator's camera: an OpenCV capture device (``camera.source = "opencv"``,
``/dev/video0`` or an index; or a video file, looping) grabbed at the camera rate in this process and
written frame by frame, with its capture time on CLOCK_MONOTONIC, into the ring
(``edge_agent.frame_ring``). The edge runs with ``camera.source = "shm"`` and ``camera.ring`` the same
name, exactly as on the simulator: camera → ring → edge.

If the device stops delivering, this process exits non-zero with the reason; the edge sees its frames
age and holds with a stale-camera fault (it never acts on an old picture), and follows a restarted
``bilivla capture`` on the same ring by itself.
"""

from __future__ import annotations

import logging
import os
import threading

from edge_agent.camera import CameraError, Frame, open_camera
from edge_agent.config import CameraConfig
from edge_agent.frame_ring import FrameRingWriter

log = logging.getLogger("bilivla.capture")

# No frame from the device for this long: it has stopped, and so does this process (non-zero).
SILENT_DEVICE_S = 2.0


class CaptureError(RuntimeError):
    """The device or the ring could not be opened, or the device stopped: the message says which."""


def run_capture(config: CameraConfig, ring: str, stop: threading.Event) -> int:
    """Capture until ``stop`` is set; returns the number of frames written. Raises ``CaptureError``."""
    from edge_agent.frame_ring import FrameRingError

    if config.source not in ("opencv", "file"):
        raise CaptureError(
            f"bilivla capture reads a capture device (opencv) or a video file (file), not {config.source!r}"
        )
    try:
        camera = open_camera(config)
        writer = FrameRingWriter.create(ring, config.width, config.height)
    except (CameraError, FrameRingError) as exc:
        raise CaptureError(str(exc)) from exc
    written = 0

    def publish(frame: Frame) -> None:
        nonlocal written
        writer.write(frame.image, int(frame.captured_mono * 1e9))
        written += 1

    camera.add_listener(publish)
    try:
        try:
            camera.start()
            camera.wait_first_frame(config.first_frame_timeout_s)
        except CameraError as exc:
            raise CaptureError(str(exc)) from exc
        where = config.device if config.source == "opencv" else config.path
        log.info("capture (pid %d): %s %s at %.0f FPS into frame ring %r", os.getpid(), config.source, where,
                 config.fps, ring)  # fmt: skip
        while not stop.wait(0.2):
            if camera.error is not None:
                raise CaptureError(f"the camera stopped delivering frames: {camera.error}") from camera.error
            try:
                camera.read_latest(SILENT_DEVICE_S)
            except CameraError as exc:
                raise CaptureError(
                    f"the camera stopped delivering frames ({exc}): check the cable and the device"
                ) from exc
    finally:
        camera.stop()
        writer.close()
    return written
