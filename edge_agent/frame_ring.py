"""A shared-memory frame ring: one capture process writes camera frames, the edge reads the newest.

The camera boundary between processes on the cart. ``bilivla capture`` (a real capture device through
OpenCV) and ``bilivla sim`` (the phantom) write; the edge's camera source ``shm`` reads. The edge
cannot tell which one writes, and nothing of either is imported into it.

Layout of the segment (``multiprocessing.shared_memory``, ``/dev/shm/<name>`` on Linux), all
integers little-endian, 8-byte aligned so each counter is written by one aligned store::

    header (64 bytes)
      0  magic "BLVRING1"      8  version, width, height, channels (u32 each)
     24  slots (u32)          28  writer pid (u32)       32  created_ns (u64, CLOCK_MONOTONIC)
     40  latest frame id (u64; 0: none yet)               48  reserved
    slot i (64-byte header + width × height × channels bytes, BGR uint8)
      0  sequence (u64)        8  frame id (u64)         16  captured_ns (u64, CLOCK_MONOTONIC)

Frame ids count from 1. The writer publishes frame ``n`` in slot ``n % slots`` as a seqlock: sequence
``2n − 1`` (odd: being written), the pixels and the stamps, then sequence ``2n`` (even: complete), then
``latest = n``. A reader takes ``latest``, checks its slot's sequence is ``2·latest``, copies the
pixels out and checks the sequence again: any change means the writer came round meanwhile, and the
copy is thrown away (``torn`` counts them), so a reader never hands out a torn frame. The ring holds
``slots`` frames so a reader has ``slots − 1`` frame periods to copy one (a 640×480 copy takes ~0.1 ms).

Capture times are ``time.monotonic_ns()`` in the writer: CLOCK_MONOTONIC is one clock for every process
on the host, so the edge's frame-age check is against the moment the frame was captured, not when it
was read. Ordering: the seqlock relies on the CPU keeping stores in order as other cores see them
(x86-64's total store order); Python has no memory fence to add on weakly ordered CPUs (aarch64).

Exceptions: ``FrameRingError`` (``RuntimeError``): the segment is missing, not a ring, of another
size, or already written by a live process; the message names the ring and what to start.
"""

from __future__ import annotations

import contextlib
import os
import struct
import time
from dataclasses import dataclass
from multiprocessing import resource_tracker, shared_memory
from typing import Any

import numpy as np

MAGIC = b"BLVRING1"
VERSION = 1
HEADER_BYTES = 64
SLOT_HEADER_BYTES = 64
_HEADER = struct.Struct("<8sIIIIIIQ")  # magic, version, width, height, channels, slots, pid, created_ns
_LATEST = 40 // 8  # index of the latest frame id among the header's u64 words


class FrameRingError(RuntimeError):
    """The ring cannot be created or opened: the message names it and what to check."""


@dataclass(frozen=True, slots=True)
class RingFrame:
    """A frame copied out of the ring."""

    image: np.ndarray  # H×W×C uint8, BGR
    frame_id: int  # from 1, increasing
    captured_ns: int  # time.monotonic_ns() in the writer when the frame was captured


def _slot_stride(width: int, height: int, channels: int) -> int:
    data = width * height * channels
    return SLOT_HEADER_BYTES + (data + 63) // 64 * 64


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class _Ring:
    """The views both sides use on a mapped segment."""

    def __init__(self, shm: shared_memory.SharedMemory, width: int, height: int, channels: int, slots: int) -> None:
        self.shm = shm
        self.width, self.height, self.channels, self.slots = width, height, channels, slots
        stride = _slot_stride(width, height, channels)
        buf = shm.buf
        assert buf is not None
        self.header = np.ndarray((HEADER_BYTES // 8,), np.uint64, buf, 0)
        self.slot_words = [np.ndarray((3,), np.uint64, buf, HEADER_BYTES + i * stride) for i in range(slots)]
        self.pixels = [
            np.ndarray((height, width, channels), np.uint8, buf, HEADER_BYTES + i * stride + SLOT_HEADER_BYTES)
            for i in range(slots)
        ]

    @property
    def latest(self) -> int:
        return int(self.header[_LATEST])

    def release(self) -> None:
        # The numpy views hold the buffer: drop them before the segment is closed.
        self.header = np.zeros(0, np.uint64)
        self.slot_words, self.pixels = [], []
        self.shm.close()


class FrameRingWriter:
    """Creates the ring ``name`` and publishes frames into it (one writer per ring).

    ``create`` raises ``FrameRingError`` when a live process already writes a ring of that name; a
    ring left by a dead writer is replaced. ``close`` unlinks it (readers keep their mapping and see
    no new frame: their frames go stale)."""

    def __init__(self, ring: _Ring, name: str) -> None:
        self._ring = ring
        self.name = name
        self._next = ring.latest + 1

    @classmethod
    def create(
        cls, name: str, width: int = 640, height: int = 480, channels: int = 3, slots: int = 8
    ) -> FrameRingWriter:
        if slots < 2:
            raise FrameRingError(f"a frame ring needs at least 2 slots, not {slots}")
        size = HEADER_BYTES + slots * _slot_stride(width, height, channels)
        try:
            shm = shared_memory.SharedMemory(name=name, create=True, size=size)
        except FileExistsError:
            old = _open_segment(name)
            try:
                pid = _read_header(old)[6] if old.size >= HEADER_BYTES else 0
            finally:
                old.close()
            if _pid_alive(pid) and pid != os.getpid():
                raise FrameRingError(
                    f"frame ring {name!r} is already written by process {pid}: stop it, or give this one another "
                    "ring name"
                ) from None
            with contextlib.suppress(FileNotFoundError):
                shared_memory.SharedMemory(name=name).unlink()  # left by a writer that died
            shm = shared_memory.SharedMemory(name=name, create=True, size=size)
        _WRITING.add(name)
        assert shm.buf is not None
        shm.buf[:HEADER_BYTES] = bytes(HEADER_BYTES)
        _HEADER.pack_into(shm.buf, 0, MAGIC, VERSION, width, height, channels, slots, os.getpid(), time.monotonic_ns())
        return cls(_Ring(shm, width, height, channels, slots), name)

    @property
    def shape(self) -> tuple[int, int, int]:
        return self._ring.height, self._ring.width, self._ring.channels

    def write(self, image: np.ndarray, captured_ns: int | None = None) -> int:
        """Publish ``image`` (H×W×C uint8 of the ring's size); returns its frame id. Raises ``ValueError``
        for another shape or dtype."""
        ring = self._ring
        if image.shape != self.shape or image.dtype != np.uint8:
            raise ValueError(
                f"frame of shape {image.shape} {image.dtype}, the ring {self.name!r} holds {self.shape} uint8"
            )
        frame_id = self._next
        self._next += 1
        slot = frame_id % ring.slots
        words = ring.slot_words[slot]
        words[0] = 2 * frame_id - 1  # odd: being written
        np.copyto(ring.pixels[slot], image)
        words[1] = frame_id
        words[2] = time.monotonic_ns() if captured_ns is None else captured_ns
        words[0] = 2 * frame_id  # even: complete
        ring.header[_LATEST] = frame_id
        return frame_id

    def close(self, unlink: bool = True) -> None:
        shm = self._ring.shm
        self._ring.release()
        if unlink:
            with contextlib.suppress(FileNotFoundError):
                shm.unlink()
        _WRITING.discard(self.name)


def _read_header(shm: shared_memory.SharedMemory) -> tuple[Any, ...]:
    assert shm.buf is not None
    return _HEADER.unpack_from(bytes(shm.buf[: _HEADER.size]))


def _open_segment(name: str) -> shared_memory.SharedMemory:
    """Map an existing segment without handing it to this process's resource tracker: before Python
    3.13, attaching registers the segment there too, and the tracker would unlink the writer's ring
    when this reader exits. (A ring this process writes stays registered: its tracker unlinks it if
    this process dies without closing it.)"""
    shm = shared_memory.SharedMemory(name=name)
    if name not in _WRITING:
        with contextlib.suppress(Exception):
            resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
    return shm


_WRITING: set[str] = set()  # rings this process has created and not yet closed


class FrameRingReader:
    """Reads the newest frame of ring ``name`` (any number of readers). ``open`` raises
    ``FrameRingError`` when there is no such ring or it is not one."""

    def __init__(self, ring: _Ring, name: str, writer_pid: int, created_ns: int) -> None:
        self._ring = ring
        self.name = name
        self.writer_pid = writer_pid
        self.created_ns = created_ns
        self.torn = 0  # copies thrown away because the writer came round meanwhile

    @classmethod
    def open(cls, name: str) -> FrameRingReader:
        try:
            shm = _open_segment(name)
        except FileNotFoundError:
            raise FrameRingError(
                f"no frame ring {name!r}: start its writer first (`bilivla capture --ring {name}` for the camera, "
                "or `bilivla edge --sim`, which starts the simulator)"
            ) from None
        if shm.size < HEADER_BYTES:
            shm.close()
            raise FrameRingError(f"shared memory {name!r} is not a frame ring (too small)")
        magic, version, width, height, channels, slots, pid, created = _read_header(shm)
        if magic != MAGIC or version != VERSION:
            shm.close()
            raise FrameRingError(f"shared memory {name!r} is not a frame ring of version {VERSION}")
        if shm.size < HEADER_BYTES + slots * _slot_stride(width, height, channels):
            shm.close()
            raise FrameRingError(f"frame ring {name!r} is shorter than its header says")
        return cls(_Ring(shm, width, height, channels, slots), name, pid, created)

    @property
    def shape(self) -> tuple[int, int, int]:
        return self._ring.height, self._ring.width, self._ring.channels

    @property
    def latest_id(self) -> int:
        """The newest complete frame's id (0: none yet)."""
        return self._ring.latest

    def writer_alive(self) -> bool:
        return _pid_alive(self.writer_pid)

    def read_latest(self, newer_than: int = 0, attempts: int = 4) -> RingFrame | None:
        """A copy of the newest complete frame if its id is above ``newer_than``, else None; None too
        when every attempt raced the writer (counted in ``torn``)."""
        ring = self._ring
        for _ in range(attempts):
            frame_id = ring.latest
            if frame_id <= newer_than:
                return None
            words = ring.slot_words[frame_id % ring.slots]
            sequence = int(words[0])
            if sequence != 2 * frame_id:  # overwritten already by a newer frame: take that one
                continue
            image = ring.pixels[frame_id % ring.slots].copy()
            captured_ns = int(words[2])
            if int(words[0]) == sequence:
                return RingFrame(image, frame_id, captured_ns)
            self.torn += 1
        return None

    def close(self) -> None:
        self._ring.release()
