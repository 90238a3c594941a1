"""Camera sources: newest frame wins, staleness is an error, a video file plays and loops."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_agent.camera import (
    CameraSource,
    CameraStaleError,
    CameraUnavailableError,
    VideoFileCamera,
    open_camera,
)
from edge_agent.config import CameraConfig

pytestmark = pytest.mark.timeout(60)


class CountingCamera(CameraSource):
    def __init__(self, fps: float) -> None:
        super().__init__(fps)
        self.grabs = 0
        self.frozen = False

    def _open(self) -> None:
        pass

    def _grab(self) -> np.ndarray | None:
        if self.frozen:
            return None
        self.grabs += 1
        return np.full((48, 64, 3), self.grabs % 255, np.uint8)


def test_newest_frame_wins_and_staleness_raises() -> None:
    camera = CountingCamera(fps=100)
    with pytest.raises(CameraStaleError, match="no frame"):
        camera.read_latest(1.0)
    camera.start()
    try:
        camera.wait_first_frame(2.0)
        time.sleep(0.1)
        frame = camera.read_latest(0.05)
        assert frame.index >= 3 and frame.age_s() < 0.05
        camera.frozen = True
        time.sleep(0.15)
        with pytest.raises(CameraStaleError, match="ms old"):
            camera.read_latest(0.1)
    finally:
        camera.stop()


def test_video_file_plays_and_loops(tmp_path: Path) -> None:
    path = tmp_path / "scope.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (320, 240))
    assert writer.isOpened()
    for i in range(5):
        writer.write(np.full((240, 320, 3), 40 * i, np.uint8))
    writer.release()
    camera = open_camera(CameraConfig(source="file", path=str(path), fps=60, width=640, height=480))
    assert isinstance(camera, VideoFileCamera)
    camera.start()
    try:
        first = camera.wait_first_frame(5.0)
        assert first.image.shape == (480, 640, 3)
        time.sleep(0.3)  # 18 grabs at 60 fps: more than the 5 frames in the file
        assert camera.read_latest(0.2).index > 10 and camera.error is None
    finally:
        camera.stop()


def test_unknown_source_and_missing_device_are_clear() -> None:
    with pytest.raises(CameraUnavailableError, match="Did you mean 'file'"):
        open_camera(CameraConfig(source="fil"))
    with pytest.raises(CameraUnavailableError, match=r"needs camera\.path"):
        open_camera(CameraConfig(source="file"))
    camera = open_camera(CameraConfig(source="file", path="/nonexistent/scope.avi"))
    with pytest.raises(CameraUnavailableError, match="cannot open camera"):
        camera.start()
