"""A batch in flight on a shared base, as the model-operation tests need one: its lock held from another thread."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from typing import Any


@contextlib.contextmanager
def batch_in_flight(lock: Any) -> Iterator[None]:
    """Hold ``lock`` (a ``BasePool`` base's) from another thread, as a batch on that base does, until the
    block ends; anything that needs the base meanwhile (a load beside it) waits."""
    holding, released = threading.Event(), threading.Event()

    def hold() -> None:
        with lock:
            holding.set()
            released.wait(60)

    holder = threading.Thread(target=hold, name="batch-in-flight", daemon=True)
    holder.start()
    if not holding.wait(10):
        raise AssertionError("the base's lock was not free within 10 s")
    try:
        yield
    finally:
        released.set()
        holder.join(10)
