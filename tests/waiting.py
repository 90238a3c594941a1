"""Polling with a deadline, for tests that wait on threads, buses and processes."""

from __future__ import annotations

import contextlib
import gc
import os
import time
from collections.abc import Callable, Iterator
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


# The longest this development machine (2 vCPUs, shared) stalls a SCHED_FIFO thread: 104.4 ms over 600 s
# at a load average of 11 (412 stalls of 90-105 ms: the host's, not ours). Time bounds of safety reactions
# add it once, never more.
HOST_STALL_S = 0.12


@contextlib.contextmanager
def edge_priority(realtime: bool = True) -> Iterator[None]:
    """Run the calling thread, and every thread it starts meanwhile, as the edge process runs its own
    (apps.edge.run_edge: SCHED_FIFO at ``EdgeConfig.process_realtime_priority``, the objects of start-up
    frozen), then restore it. Where the OS refuses, nothing changes and the refusal is logged
    (services.realtime). ``realtime=False``: only the objects frozen, the threads at normal priority."""
    from edge_agent.config import EdgeConfig
    from services.realtime import freeze_startup_objects, make_current_thread_realtime

    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    if realtime:
        make_current_thread_realtime(EdgeConfig.process_realtime_priority, "the test's edge threads")
    freeze_startup_objects()  # the test process's objects too: the collector would pause over them
    try:
        yield
    finally:
        gc.unfreeze()
        os.sched_setscheduler(0, policy, param)
