"""Polling with a deadline, for tests that wait on threads, buses and processes."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import pytest


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str) -> float:
    """Poll ``predicate`` every millisecond; the seconds it took. Fails the test after ``timeout_s``."""
    start = time.monotonic()
    while not predicate():
        if time.monotonic() - start > timeout_s:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.001)
    return time.monotonic() - start


def process_alive(pid: int) -> bool:
    """The process exists and is not a zombie (a zombie still answers kill(0))."""
    import os

    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def group_pids(log_dir: Path) -> list[int]:
    """The pids ``services.processes.ProcessGroup`` wrote to ``log_dir/pids``."""
    return [int(line.split()[1]) for line in (log_dir / "pids").read_text().splitlines()]
