"""The operator's side of the wire: send StageCommand / Control to a cart, watch its state.

Used by ``bilivla stage``, ``bilivla control`` and the demo; the console (web) speaks the same.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import zenoh

from protos import pb
from services import keys
from services.domain import ControlCommand, Stage
from services.wire import CONTROL_TO_PB, STAGE_TO_PB


class CartLink:
    """A session-bound handle on one cart: commands out (reliable), state in (newest kept)."""

    def __init__(self, session: zenoh.Session, cart_id: str, operator_id: str = "operator") -> None:
        self.cart_id = cart_id
        self.operator_id = operator_id
        self._stage = session.declare_publisher(
            keys.stage(cart_id),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._control = session.declare_publisher(
            keys.control(cart_id),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self._state: pb.EdgeState | None = None
        self._changed = threading.Condition()
        self._sub = session.declare_subscriber(keys.state(cart_id), self._on_state)
        self._alive: set[str] = set()
        self._liveliness = session.liveliness().declare_subscriber(
            keys.alive_cart(cart_id), self._on_alive, history=True
        )

    def _on_state(self, sample: zenoh.Sample) -> None:
        state = pb.EdgeState.FromString(sample.payload.to_bytes())
        with self._changed:
            self._state = state
            self._changed.notify_all()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        with self._changed:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(str(sample.key_expr))
            else:
                self._alive.discard(str(sample.key_expr))
            self._changed.notify_all()

    @property
    def alive(self) -> bool:
        return bool(self._alive)

    @property
    def state(self) -> pb.EdgeState | None:
        return self._state

    def send_stage(self, stage: Stage, instruction: str = "") -> None:
        message = pb.StageCommand(
            stage=STAGE_TO_PB[stage],
            instruction=instruction,
            operator_id=self.operator_id,
        )
        self._stage.put(message.SerializeToString())

    def send_control(self, command: ControlCommand, reason: str = "") -> None:
        message = pb.Control(
            command=CONTROL_TO_PB[command],
            operator_id=self.operator_id,
            reason=reason,
        )
        self._control.put(message.SerializeToString())

    def wait_for(self, predicate: Callable[[pb.EdgeState], bool], timeout_s: float) -> pb.EdgeState | None:
        """Wait until ``predicate(state)`` holds; returns that state or None on timeout."""
        end = time.monotonic() + timeout_s
        with self._changed:
            while True:
                if self._state is not None and predicate(self._state):
                    return self._state
                remaining = end - time.monotonic()
                if remaining <= 0:
                    return None
                self._changed.wait(remaining)

    def wait_alive(self, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        with self._changed:
            while not self._alive:
                remaining = end - time.monotonic()
                if remaining <= 0:
                    return False
                self._changed.wait(remaining)
        return True

    def close(self) -> None:
        self._sub.undeclare()
        self._liveliness.undeclare()
        self._stage.undeclare()
        self._control.undeclare()
