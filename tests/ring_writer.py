"""A frame-ring writer in a process of its own, for the ring's and the ``shm`` camera's tests:
``python -m tests.ring_writer NAME [--fps F] [--slots S] [--width W --height H]`` writes uniform
frames (every pixel = frame id % 251) as fast as asked (fps 0: flat out) and prints ``ready`` once the
first is in the ring."""

from __future__ import annotations

import argparse
import signal
import sys
import time

import numpy as np

from edge_agent.frame_ring import FrameRingWriter


def uniform(frame_id: int, shape: tuple[int, int, int]) -> np.ndarray:
    return np.full(shape, frame_id % 251, np.uint8)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("name")
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--slots", type=int, default=8)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    args = parser.parse_args()
    stop = False

    def on_signal(_signum: int, _frame: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    writer = FrameRingWriter.create(args.name, args.width, args.height, slots=args.slots)
    shape = writer.shape
    frames = [uniform(i, shape) for i in range(251)]
    period = 1.0 / args.fps if args.fps > 0 else 0.0
    next_id = 1
    try:
        while not stop:
            written = writer.write(frames[next_id % 251])
            assert written == next_id
            if next_id == 1:
                print("ready", flush=True)
            next_id += 1
            if period:
                time.sleep(period)
    finally:
        writer.close()
    sys.exit(0)


if __name__ == "__main__":
    main()
