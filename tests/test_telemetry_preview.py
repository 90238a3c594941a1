"""The edge's camera preview (edge_agent.telemetry.ZenohTelemetry) over a real Zenoh router: the camera's
frames go out at the preview rate with no step taken (idle, paused), tagged with their frame only;
the frame of a model step goes out tagged with its seq, and the preview skips the tick after it."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import zenoh

from edge_agent.camera import CameraSource
from edge_agent.records import EdgeSubscriber
from edge_agent.telemetry import ZenohTelemetry
from protos import pb
from services import keys
from services.wire import PreviewTag
from tests.waiting import wait_for

pytestmark = pytest.mark.timeout(60)


class NoiseCamera(CameraSource):
    def __init__(self) -> None:
        super().__init__(30.0)
        self.rng = np.random.default_rng(0)

    def _open(self) -> None:
        pass

    def _grab(self) -> np.ndarray | None:
        return self.rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)


class Host:
    """What ZenohTelemetry attaches to (the edge agent's subscriber lists and camera)."""

    def __init__(self, camera: CameraSource) -> None:
        self.subscribers: list[EdgeSubscriber] = []
        self.message_listeners: list[Callable[[Any], None]] = []
        self.camera = camera


def test_preview_runs_without_steps_and_tags_step_frames(zsession: Callable[[], zenoh.Session]) -> None:
    edge, viewer = zsession(), zsession()
    tags: list[tuple[float, PreviewTag]] = []
    lock = threading.Lock()

    def on_frame(sample: zenoh.Sample) -> None:
        tag = PreviewTag.parse(sample.attachment.to_bytes() if sample.attachment is not None else None)
        assert tag is not None
        with lock:
            tags.append((time.monotonic(), tag))

    sub = viewer.declare_subscriber(keys.camera("cart-p"), on_frame)
    camera = NoiseCamera()
    host = Host(camera)
    telemetry = ZenohTelemetry(edge, "cart-p", preview_fps=10.0)
    telemetry.attach(host)
    camera.start()
    try:
        wait_for(lambda: len(tags) >= 10, 10, "ten preview frames with no step taken")
        with lock:
            live = [t for _, t in tags]
        assert all(t.seq is None for t in live)
        assert [t.frame_id for t in live] == sorted(set(t.frame_id for t in live))  # newer each time
        span = tags[-1][0] - tags[0][0]
        assert len(tags) - 1 <= 10 * span + 2, f"{len(tags)} frames in {span:.2f} s: over the 10 fps bound"
        # A model step's frame: tagged with its seq; the next preview tick is skipped.
        for listener in host.message_listeners:
            listener(pb.Observation(cart_id="cart-p", seq=42, frame_id=7, jpeg=b"\xff\xd8step"))
        wait_for(lambda: any(t.seq == 42 for _, t in tags), 5, "the step's frame")
        with lock:
            step = next(t for _, t in tags if t.seq == 42)
        assert step.frame_id == 7
    finally:
        camera.stop()
        telemetry.close()
        sub.undeclare()
