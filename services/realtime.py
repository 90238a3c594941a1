"""Real-time scheduling for the few threads whose lateness is a safety event (the CANopen master's
heartbeat and receive threads; the simulated drives' firmware loop).

``SCHED_FIFO`` through ``os.sched_setscheduler`` needs ``CAP_SYS_NICE`` or an ``RLIMIT_RTPRIO`` of at
least the priority (a container: ``cap_add: [SYS_NICE]`` for root, ``ulimits: rtprio`` for a non-root
user; see deploy/cart/compose.yaml). A refusal is logged once per thread name and is not fatal: the
thread then runs at normal priority and the heartbeat margins (docs/deploy.md) still hold on an
unloaded machine.

Linux applies the policy per thread (``pid`` 0 is the calling thread), and threads started by a
real-time thread inherit its policy: call this at the top of the thread's own run loop.

One real-time thread in a Python process is not enough on a loaded machine: the interpreter lock is
held by whichever thread runs Python, and when the OS deschedules that thread for another process the
real-time thread waits for it. Measured on the 2-core development machine at a load average of 11: one
busy Python thread beside a SCHED_FIFO thread made the latter up to 344 ms late (100 ms without it, the
host's own stalls); with the busy thread at SCHED_FIFO 1 too, 100 ms again. So the edge process runs
every thread at the lowest real-time priority (``make_current_thread_realtime(1, …)`` on the main
thread before any other starts: they inherit it) and the CAN threads above it.

The other stop-the-world pause of a Python process is the cyclic garbage collector: a full collection
holds the interpreter lock for every object it tracks (about 55,000 in the edge once started: 25-37 ms at
SCHED_FIFO on that machine, 100-270 ms measured in the test process). ``freeze_startup_objects`` moves
what start-up built out of its reach (``gc.freeze``), so later collections see only what the loop makes.
"""

from __future__ import annotations

import gc
import logging
import os

log = logging.getLogger(__name__)


def make_current_thread_realtime(priority: int, what: str) -> bool:
    """Run the calling thread under ``SCHED_FIFO`` at ``priority`` (1–99); 0 leaves it as it is.

    Returns whether the thread is now real-time. Never raises: a refusal is logged as a warning that
    names ``what`` and the capability that is missing.
    """
    if priority <= 0:
        return False
    if not hasattr(os, "sched_setscheduler"):
        log.warning("%s runs at normal priority: this OS has no SCHED_FIFO", what)
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as exc:
        log.warning(
            "%s runs at normal priority: SCHED_FIFO %d refused (%s); grant CAP_SYS_NICE or an rtprio limit "
            "of at least %d to the process",
            what,
            priority,
            exc.strerror or exc,
            priority,
        )
        return False
    log.info("%s runs under SCHED_FIFO priority %d", what, priority)
    return True


def freeze_startup_objects() -> None:
    """Collect once, then exempt every object alive now from later collections (``gc.freeze``): call it
    once the process has started (modules imported, the agent built); later garbage is still collected."""
    gc.collect()
    gc.freeze()
