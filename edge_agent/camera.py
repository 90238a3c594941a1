"""Camera sources behind one interface.

A source runs its own capture thread at the camera rate and keeps only the newest frame; the edge
reads it with ``read_latest(max_age_s)``, which raises instead of handing back a stale picture. Frame
age is measured on the edge's monotonic clock (``time.monotonic``), never on wall-clock time.

Exceptions::

    CameraError
     ├── CameraUnavailableError   the device or file cannot be opened / stopped delivering
     └── CameraStaleError         the newest frame is older than the caller allows

Sources are chosen by name (``opencv``, ``file``, ``shm``) with lazy imports, like python-can's interface
table. ``shm`` reads the shared-memory frame ring (``edge_agent.frame_ring``) that another process
writes: ``bilivla capture`` from a capture device, or the simulator; a cart runs camera → ring → edge
whichever writes it.
"""

from __future__ import annotations

import importlib
import logging
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from edge_agent.config import CameraConfig

log = logging.getLogger(__name__)


class CameraError(RuntimeError):
    """Base of camera failures."""


class CameraUnavailableError(CameraError):
    """The camera cannot be opened or has stopped delivering frames."""


class CameraStaleError(CameraError):
    """The newest frame is older than the caller's limit."""


@dataclass(frozen=True, slots=True)
class Frame:
    image: np.ndarray  # H×W×3 uint8, BGR (OpenCV order)
    captured_mono: float  # time.monotonic() when it was captured (CLOCK_MONOTONIC: one clock per host)
    index: int  # the camera's frame number, increasing per source (the ring's frame id for ``shm``)
    # time.monotonic() when the edge received it (0: not known). Capture to arrival is the camera's own
    # latency (exposure, readout, transfer; the simulator's render), which no step can shorten.
    arrived_mono: float = 0.0

    def age_s(self, now: float | None = None) -> float:
        return (time.monotonic() if now is None else now) - self.captured_mono


FrameListener = Callable[[Frame], None]


class CameraSource(ABC):
    """A camera that grabs frames in its own thread at ``fps`` and keeps the newest one.

    Subclasses implement ``_open``, ``_grab`` (return one BGR image or ``None`` when no frame came)
    and ``_close``. Listeners registered with ``add_listener`` are called in the capture thread for
    every new frame: that is where camera-rate checks (the local wall-contact detector) run.
    """

    # Stamp a frame when ``_grab`` starts (the source samples the scene then, as the simulator does)
    # instead of when it returns (a device whose read returns the frame just exposed).
    stamp_before_grab = False

    def __init__(self, fps: float = 30.0) -> None:
        self.fps = fps
        # How often the capture thread asks for a frame (a source that polls may ask more often).
        self.poll_period_s = 1.0 / fps
        self._latest: Frame | None = None
        self._lock = threading.Condition()  # notified on every new frame (wait_for_frame)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._listeners: list[FrameListener] = []
        self._index = 1  # frame numbers count from 1: 0 means none on the wire
        self.error: BaseException | None = None

    @abstractmethod
    def _open(self) -> None: ...

    @abstractmethod
    def _grab(self) -> np.ndarray | None: ...

    def _close(self) -> None:  # noqa: B027 - optional hook
        pass

    def _next_frame(self) -> Frame | None:
        """The next frame, stamped now and numbered by this source; a source whose frames carry their
        own capture time and number (the frame ring) overrides this instead of ``_grab``."""
        started = time.monotonic()
        image = self._grab()
        if image is None:
            return None
        now = time.monotonic()
        frame = Frame(image, started if self.stamp_before_grab else now, self._index, now)
        self._index += 1
        return frame

    def add_listener(self, listener: FrameListener) -> None:
        self._listeners.append(listener)

    def start(self) -> None:
        """Open the device and start capturing. Raises ``CameraUnavailableError``."""
        self._open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"camera-{type(self).__name__}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close()

    def wait_first_frame(self, timeout_s: float) -> Frame:
        """Block until the first frame arrives. Raises ``CameraUnavailableError`` after ``timeout_s``."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self._lock:
                frame = self._latest
            if frame is not None:
                return frame
            if self.error is not None:
                raise CameraUnavailableError(f"camera failed before its first frame: {self.error}") from self.error
            time.sleep(0.005)
        raise CameraUnavailableError(f"no frame within {timeout_s:.1f} s of starting: check the camera")

    def wait_for_frame(self, captured_after: float, timeout_s: float) -> Frame | None:
        """The newest frame once one captured after ``captured_after`` (monotonic seconds) is there, waiting
        at most ``timeout_s`` for it; None when none came in time (the caller's ``read_latest`` still judges
        the newest frame's age)."""
        end = time.monotonic() + timeout_s
        with self._lock:
            while self._latest is None or self._latest.captured_mono <= captured_after:
                left = end - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    return None
                self._lock.wait(left)
            return self._latest

    def read_latest(self, max_age_s: float) -> Frame:
        """The newest frame. Raises ``CameraStaleError`` if it is older than ``max_age_s``."""
        with self._lock:
            frame = self._latest
        if frame is None:
            raise CameraStaleError("no frame received yet: check the camera connection")
        age = frame.age_s()
        if age > max_age_s:
            raise CameraStaleError(f"newest frame is {age * 1000:.0f} ms old (limit {max_age_s * 1000:.0f} ms)")
        return frame

    def _run(self) -> None:
        period = self.poll_period_s
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                frame = self._next_frame()
            except Exception as exc:  # a dying device: keep the error, stop delivering
                self.error = exc
                return
            if frame is not None:
                with self._lock:
                    self._latest = frame
                    self._lock.notify_all()
                for listener in self._listeners:
                    listener(frame)
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()


class OpenCVCamera(CameraSource):
    """A capture device through OpenCV (``cv2.VideoCapture``), resized to the configured size."""

    def __init__(self, device: str | int, width: int, height: int, fps: float) -> None:
        super().__init__(fps)
        self.device = int(device) if isinstance(device, str) and device.isdigit() else device
        self.width, self.height = width, height
        self._cap: Any = None

    def _open(self) -> None:
        import cv2

        cap = cv2.VideoCapture(self.device)
        if not cap.isOpened():
            raise CameraUnavailableError(f"cannot open camera {self.device!r}: check the cable and the device path")
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        self._cap = cap

    def _grab(self) -> np.ndarray | None:
        import cv2

        ok, image = self._cap.read()
        if not ok:
            return None
        if image.shape[1] != self.width or image.shape[0] != self.height:
            image = cv2.resize(image, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return image

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class VideoFileCamera(OpenCVCamera):
    """A recorded video played at the camera rate, looping at its end."""

    def __init__(self, path: str, width: int, height: int, fps: float) -> None:
        super().__init__(path, width, height, fps)

    def _grab(self) -> np.ndarray | None:
        import cv2

        image = super()._grab()
        if image is None:  # end of file: loop
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            image = super()._grab()
            if image is None:
                raise CameraUnavailableError(f"video file {self.device!r} delivers no frames")
        return image


class ShmCamera(CameraSource):
    """The newest frames of the shared-memory frame ring ``ring`` (``edge_agent.frame_ring``) that
    another process writes (``bilivla capture`` or the simulator), with the writer's capture times
    and frame ids.

    The capture thread polls the ring every ``poll_period_s`` (a read of one counter; a frame is copied
    only when a new one is there), so a frame reaches the edge within that of being written. When no
    new frame came for ``reattach_after_s`` it looks whether a restarted writer made a new ring under
    the same name and follows it; until then the frames simply age, and the step's frame-age check
    (``read_latest``) turns that into a stale-camera fault, naming the writer when it has exited.
    """

    def __init__(
        self,
        ring: str,
        width: int,
        height: int,
        fps: float,
        poll_period_s: float = 0.002,
        reattach_after_s: float = 0.5,
        attach_timeout_s: float = 2.0,
    ) -> None:
        super().__init__(fps)
        self.ring = ring
        self.attach_timeout_s = attach_timeout_s
        self.width, self.height = width, height
        self.poll_period_s = poll_period_s
        self.reattach_after_s = reattach_after_s
        self._reader: Any = None
        self._last_id = 0
        self._last_new = 0.0
        self._last_look = 0.0

    def _attach(self) -> Any:
        from edge_agent.frame_ring import FrameRingError, FrameRingReader

        try:
            reader = FrameRingReader.open(self.ring)
        except FrameRingError as exc:
            raise CameraUnavailableError(str(exc)) from exc
        if reader.shape != (self.height, self.width, 3):
            reader.close()
            raise CameraUnavailableError(
                f"frame ring {self.ring!r} holds {reader.shape[1]}×{reader.shape[0]} frames, the camera config says "
                f"{self.width}×{self.height}"
            )
        return reader

    def _open(self) -> None:
        # The writer may be starting beside the edge (a cart starts both services at once): its ring may
        # not exist or not be initialised for a moment. Past attach_timeout_s the error stands.
        end = time.monotonic() + self.attach_timeout_s
        while True:
            try:
                self._reader = self._attach()
                break
            except CameraUnavailableError:
                if time.monotonic() >= end:
                    raise
                time.sleep(0.05)
        self._last_new = self._last_look = time.monotonic()

    def _grab(self) -> np.ndarray | None:  # frames come with their own stamps: see _next_frame
        frame = self._next_frame()
        return None if frame is None else frame.image

    def _next_frame(self) -> Frame | None:
        got = self._reader.read_latest(self._last_id)
        now = time.monotonic()
        if got is None:
            if now - self._last_new > self.reattach_after_s and now - self._last_look > self.reattach_after_s:
                self._last_look = now
                self._follow_restarted_writer()
            return None
        self._last_id, self._last_new = got.frame_id, now
        return Frame(got.image, got.captured_ns / 1e9, got.frame_id, now)

    def _follow_restarted_writer(self) -> None:
        try:
            fresh = self._attach()
        except CameraUnavailableError:
            return
        old = self._reader
        if (fresh.created_ns, fresh.writer_pid) == (old.created_ns, old.writer_pid):
            fresh.close()
            return
        log.warning("frame ring %r has a new writer (process %d): following it", self.ring, fresh.writer_pid)
        self._reader, self._last_id = fresh, 0
        old.close()

    def read_latest(self, max_age_s: float) -> Frame:
        try:
            return super().read_latest(max_age_s)
        except CameraStaleError as exc:
            reader = self._reader
            if reader is not None and not reader.writer_alive():
                raise CameraStaleError(
                    f"{exc}: the writer of frame ring {self.ring!r} (process {reader.writer_pid}) has exited"
                ) from None
            raise

    def _close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None


CameraFactory = Callable[[CameraConfig], CameraSource]

# name -> "module:callable" (lazy) or a factory registered at run time by the composition root.
CAMERA_SOURCES: dict[str, str | CameraFactory] = {
    "opencv": "edge_agent.camera:_opencv_from_config",
    "file": "edge_agent.camera:_file_from_config",
    "shm": "edge_agent.camera:_shm_from_config",
}


def _opencv_from_config(config: CameraConfig) -> CameraSource:
    return OpenCVCamera(config.device, config.width, config.height, config.fps)


def _file_from_config(config: CameraConfig) -> CameraSource:
    if not config.path:
        raise CameraUnavailableError("camera.source = 'file' needs camera.path")
    return VideoFileCamera(config.path, config.width, config.height, config.fps)


def _shm_from_config(config: CameraConfig) -> CameraSource:
    if not config.ring:
        raise CameraUnavailableError("camera.source = 'shm' needs camera.ring (the frame ring's name)")
    return ShmCamera(config.ring, config.width, config.height, config.fps)


def register_camera_source(name: str, factory: str | CameraFactory) -> None:
    CAMERA_SOURCES[name] = factory


def open_camera(config: CameraConfig) -> CameraSource:
    """Build (not start) the source named by ``config.source``."""
    entry = CAMERA_SOURCES.get(config.source)
    if entry is None:
        import difflib

        close = difflib.get_close_matches(config.source, list(CAMERA_SOURCES), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise CameraUnavailableError(f"unknown camera source {config.source!r}.{hint}")
    if isinstance(entry, str):
        module, _, attr = entry.partition(":")
        entry = getattr(importlib.import_module(module), attr)
    return entry(config)
