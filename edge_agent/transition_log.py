"""The edge's text log of what the supervisor did, so that ``docker logs`` or the journal tell it.

``TransitionLog`` is a supervisor listener: one line per mode transition and per fallback onset (with its
reason and the bound it counts against); a latched fault has its own line, with its operator-readable
message, from ``EdgeAgent._act``. Estops are always logged; everything else is rate-limited per kind
of line (``RateLimiter``: at most one line per ``interval_s``, the next one saying how many were
suppressed), so a cart that oscillates between autonomous and fallback every step cannot flood the log.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Hashable

from edge_agent.supervisor import SupervisorSettings, Transition
from services.domain import Mode

log = logging.getLogger("edge_agent.supervisor")


class RateLimiter:
    """At most one line per key and ``interval_s``; ``allow`` returns whether to log and how many lines
    of that key were suppressed since the last one logged."""

    def __init__(self, interval_s: float = 5.0) -> None:
        self.interval_s = interval_s
        self._last: dict[Hashable, float] = {}
        self._suppressed: dict[Hashable, int] = {}
        self._lock = threading.Lock()

    def allow(self, key: Hashable) -> tuple[bool, int]:
        now = time.monotonic()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.interval_s:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return False, 0
            self._last[key] = now
            return True, self._suppressed.pop(key, 0)


def suppressed_note(count: int) -> str:
    return f" ({count} more like it not logged)" if count else ""


class TransitionLog:
    """Logs supervisor transitions; register with ``Supervisor.add_listener``."""

    def __init__(self, settings: SupervisorSettings, limiter: RateLimiter | None = None) -> None:
        self.settings = settings
        self.limiter = limiter if limiter is not None else RateLimiter()

    def __call__(self, transition: Transition) -> None:
        before, after = transition.before.mode, transition.after.mode
        command = transition.command
        reason = command.reason if command is not None and command.reason is not None else transition.after.last_reason
        why = f" ({reason.value})" if reason is not None else ""
        if after is Mode.FAULT:
            return  # EdgeAgent._act logs every latched fault with its message ("fault latched (…)"), once
        if after is Mode.ESTOP and before is not Mode.ESTOP:
            log.warning("EMERGENCY STOP from %s: drives quick-stopped", before.value)
        elif after is Mode.FALLBACK and before is not Mode.FALLBACK:
            allowed, suppressed = self.limiter.allow(("fallback", reason))
            if allowed:
                bounds = self.settings.supervisor
                log.warning(
                    "fallback%s: backward, retreat %d of at most %d (%.2f of %.2f rad)%s",
                    why,
                    transition.after.fallback_steps,
                    bounds.max_fallback_steps,
                    transition.after.fallback_retreat_rad,
                    bounds.max_fallback_retreat_rad,
                    suppressed_note(suppressed),
                )
        elif after is not before:
            allowed, suppressed = self.limiter.allow(("mode", before, after))
            if allowed:
                log.info("mode %s -> %s%s%s", before.value, after.value, why, suppressed_note(suppressed))
