"""The shared-memory frame ring (edge_agent.frame_ring) and the edge's ``shm`` camera on it, with the
writer in a process of its own (tests/ring_writer.py) as on a cart: no torn frame ever reaches a
reader, frames carry the writer's capture time and number, a dead writer is a stale camera that
names it, and a restarted writer is followed."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np
import pytest

from edge_agent.camera import CameraStaleError, CameraUnavailableError, ShmCamera, open_camera
from edge_agent.config import CameraConfig
from edge_agent.frame_ring import FrameRingError, FrameRingReader, FrameRingWriter
from tests.waiting import process_alive, wait_for

pytestmark = pytest.mark.timeout(60)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def ring_name() -> Iterator[str]:
    name = f"bilivla-test-{uuid.uuid4().hex[:10]}"
    yield name
    with contextlib.suppress(FileNotFoundError):
        shared_memory.SharedMemory(name=name).unlink()


def start_writer(name: str, *args: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.ring_writer", name, *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line.strip() == "ready", f"the ring writer did not start: {line!r}"
    return proc


def stop(proc: subprocess.Popen[str], sig: int = signal.SIGTERM) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
    proc.wait(timeout=10)


def test_round_trip_with_ids_and_capture_times(ring_name: str) -> None:
    writer = FrameRingWriter.create(ring_name, 64, 48, slots=3)
    reader = FrameRingReader.open(ring_name)
    try:
        assert reader.read_latest() is None and reader.latest_id == 0  # nothing written yet
        image = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
        first = writer.write(image, captured_ns=123)
        got = reader.read_latest()
        assert got is not None and (got.frame_id, got.captured_ns) == (first, 123) and first == 1
        assert np.array_equal(got.image, image)
        assert reader.read_latest(newer_than=first) is None  # nothing new
        for i in range(5):  # round the ring more than once: the newest is always whole
            writer.write(np.full((48, 64, 3), i, np.uint8))
        newest = reader.read_latest(newer_than=first)
        assert newest is not None and newest.frame_id == 6 and (newest.image == 4).all()
        with pytest.raises(ValueError, match=r"holds \(48, 64, 3\)"):
            writer.write(np.zeros((480, 640, 3), np.uint8))
    finally:
        reader.close()
        writer.close()


def test_a_missing_ring_or_a_second_live_writer_is_a_clear_error(ring_name: str) -> None:
    with pytest.raises(FrameRingError, match=r"no frame ring .*bilivla capture --ring"):
        FrameRingReader.open(ring_name)
    proc = start_writer(ring_name, "--fps", "30")
    try:
        with pytest.raises(FrameRingError, match=f"already written by process {proc.pid}"):
            FrameRingWriter.create(ring_name)
    finally:
        stop(proc)


def test_a_ring_left_by_a_dead_writer_is_replaced(ring_name: str) -> None:
    dead = subprocess.Popen(["true"])
    dead.wait()
    writer = FrameRingWriter.create(ring_name, 64, 48)
    writer.write(np.zeros((48, 64, 3), np.uint8))
    # As if the writer had died without unlinking: its pid in the header is a dead process's.
    shm = shared_memory.SharedMemory(name=ring_name)
    try:
        assert shm.buf is not None
        shm.buf[28:32] = dead.pid.to_bytes(4, "little")
    finally:
        shm.close()
    writer.close(unlink=False)
    again = FrameRingWriter.create(ring_name, 64, 48)
    try:
        assert FrameRingReader.open(ring_name).writer_pid == os.getpid()
    finally:
        again.close()


@pytest.mark.timeout(120)
def test_a_reader_never_gets_a_torn_frame(ring_name: str) -> None:
    """A writer flat out on two slots, so it is always rewriting the slot next to the newest: every frame
    a reader is handed is uniform (all pixels one frame's value), and the race the seqlock guards is
    real: a plain copy of the newest slot, unchecked, does see mixed frames."""
    proc = start_writer(ring_name, "--fps", "0", "--slots", "2")
    reader = FrameRingReader.open(ring_name)
    try:
        checked = torn_plain = 0
        end = time.monotonic() + 20.0
        while time.monotonic() < end and (checked < 2000 or torn_plain == 0):
            got = reader.read_latest(newer_than=0, attempts=1)
            if got is not None:
                value = got.frame_id % 251
                assert (got.image == value).all(), f"torn frame {got.frame_id} handed out"
                checked += 1
            ring = reader._ring  # the same copy without the seqlock's checks
            plain = ring.pixels[ring.latest % ring.slots].copy()
            torn_plain += int(plain.min() != plain.max())
        assert checked >= 200, f"only {checked} whole frames read in 20 s"
        assert torn_plain > 0, "a plain copy never raced the writer: this test could not fail"
        assert reader.torn > 0  # the seqlock threw torn copies away
    finally:
        reader.close()
        stop(proc)


def test_a_reader_exiting_leaves_the_writers_ring(ring_name: str) -> None:
    writer = FrameRingWriter.create(ring_name, 64, 48)
    try:
        writer.write(np.zeros((48, 64, 3), np.uint8))
        code = f"from edge_agent.frame_ring import FrameRingReader; r = FrameRingReader.open({ring_name!r}); r.close()"
        subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=30)
        time.sleep(0.5)  # a resource tracker would unlink the segment as the reader's process exits
        FrameRingReader.open(ring_name).close()
    finally:
        writer.close()


def test_shm_camera_frames_carry_the_writers_ids_and_times(ring_name: str) -> None:
    proc = start_writer(ring_name, "--fps", "30")
    camera = open_camera(CameraConfig(source="shm", ring=ring_name))
    try:
        camera.start()
        first = camera.wait_first_frame(5)
        wait_for(lambda: camera.read_latest(1.0).index >= first.index + 5, 5, "five more frames")
        frame = camera.read_latest(0.2)
        assert (frame.image == frame.index % 251).all()
        # The capture time is the writer's, on the host's one monotonic clock.
        assert 0 <= frame.age_s() < 0.2
    finally:
        camera.stop()
        stop(proc)


def test_a_killed_writer_is_a_stale_camera_naming_it(ring_name: str) -> None:
    proc = start_writer(ring_name, "--fps", "30")
    camera = ShmCamera(ring_name, 640, 480, 30.0)
    try:
        camera.start()
        camera.wait_first_frame(5)
        stop(proc, signal.SIGKILL)
        wait_for(lambda: not process_alive(proc.pid), 5, "the writer gone")
        time.sleep(0.3)
        with pytest.raises(
            CameraStaleError, match=f"writer of frame ring '{ring_name}' \\(process {proc.pid}\\) has exited"
        ):
            camera.read_latest(0.2)
    finally:
        camera.stop()


def test_the_camera_follows_a_restarted_writer(ring_name: str) -> None:
    first = start_writer(ring_name, "--fps", "30")
    camera = ShmCamera(ring_name, 640, 480, 30.0, reattach_after_s=0.2)
    try:
        camera.start()
        camera.wait_first_frame(5)
        stop(first)  # unlinks its ring: the camera keeps the old mapping, whose frames age
        second = start_writer(ring_name, "--fps", "30")
        try:
            wait_for(lambda: _fresh(camera), 10, "frames of the restarted writer")
        finally:
            stop(second)
    finally:
        camera.stop()


def _fresh(camera: ShmCamera) -> bool:
    try:
        camera.read_latest(0.1)
    except CameraStaleError:
        return False
    return True


def test_shm_camera_config_errors(ring_name: str) -> None:
    with pytest.raises(CameraUnavailableError, match=r"needs camera\.ring"):
        open_camera(CameraConfig(source="shm"))
    writer = FrameRingWriter.create(ring_name, 64, 48)
    try:
        with pytest.raises(CameraUnavailableError, match="holds 64×48 frames, the camera config says 640×480"):
            ShmCamera(ring_name, 640, 480, 30.0).start()
    finally:
        writer.close()


@pytest.mark.timeout(90)
def test_bilivla_capture_fills_the_ring_the_edge_reads(ring_name: str, tmp_path: Path) -> None:
    """The real-capture twin: an OpenCV capture source (a video file here, as no camera is attached)
    → ``bilivla capture`` → the ring → the edge's ``shm`` camera; a stopped capture is a stale camera."""
    import cv2

    video = tmp_path / "scope.avi"
    out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (640, 480))
    for i in range(20):
        out.write(np.full((480, 640, 3), 10 * i, np.uint8))
    out.release()
    capture = subprocess.Popen(
        [sys.executable, "-m", "apps.cli", "capture", "--file", str(video), "--ring", ring_name],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    camera = ShmCamera(ring_name, 640, 480, 30.0)
    try:
        wait_for(lambda: Path(f"/dev/shm/{ring_name}").exists() or capture.poll() is not None, 30, "the ring")
        assert capture.poll() is None, capture.communicate()[0]
        camera.start()
        first = camera.wait_first_frame(10)
        wait_for(lambda: camera.read_latest(1.0).index >= first.index + 30, 10, "the file looping into the ring")
        assert camera.read_latest(0.5).image.shape == (480, 640, 3)
        capture.send_signal(signal.SIGINT)
        assert capture.wait(10) == 0
        time.sleep(0.4)
        with pytest.raises(CameraStaleError, match="has exited"):
            camera.read_latest(0.2)
    finally:
        camera.stop()
        if capture.poll() is None:
            capture.kill()
        capture.wait(10)
