"""What an operator watches of one cart, from Zenoh: state, executed decisions, preview frames and
liveliness, kept as a JSON-ready snapshot for the web console and the ``bilivla status`` table.

Read-only by construction: a ``CartWatch`` declares subscribers only (no publisher, no token), so
watching a cart, or ceasing to, can never move it. Commands go through ``services.operator.CartLink``.

The edge counts as **lost** when its liveliness token is gone or its EdgeState stopped arriving for
longer than ``state_timeout_s`` (the edge publishes one per step, and after every command). Times are
this process's monotonic clock at receipt: the edge's own clock is never compared with ours.

Zenoh runs the callbacks on its own threads; they only update fields under a lock and then call
``on_change(kind)`` (kind: "state", "executed", "frame", "alive") outside it, which must not block.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh
from google.protobuf.message import DecodeError

from edge_agent.config import KinematicsConfig
from edge_agent.pool import Members
from protos import pb
from services import keys
from services.decision_rule import RuleConfig
from services.stats import percentile
from services.wire import PB_TO_ACTION, PB_TO_MODE, PB_TO_REASON, PB_TO_STAGE, PB_TO_TARGET, PreviewTag, is_model_step

log = logging.getLogger(__name__)

# Decision latencies kept for the sparkline and the percentiles.
LATENCY_WINDOW = 200


@dataclass(frozen=True, slots=True)
class EdgeLink:
    """Whether the operator can see the edge, and if not, why (for the "EDGE LOST" banner)."""

    lost: bool
    reason: str


def edge_link(token_alive: bool, state_age_s: float | None, state_timeout_s: float) -> EdgeLink:
    """Pure: lost when the liveliness token is gone, no EdgeState came yet, or the last is too old."""
    if not token_alive:
        return EdgeLink(True, "the cart's liveliness token is gone (edge down or network cut)")
    if state_age_s is None:
        return EdgeLink(True, "no EdgeState received yet")
    if state_age_s > state_timeout_s:
        return EdgeLink(True, f"no EdgeState for {state_age_s:.1f} s (limit {state_timeout_s:.1f} s)")
    return EdgeLink(False, "")


def _name(value: int, table: dict[int, Any]) -> str | None:
    member = table.get(value)
    return None if member is None else str(member.value)


def _joints(j: pb.JointState) -> dict[str, float]:
    return {"theta_x": j.theta_x, "theta_y": j.theta_y, "theta_z": j.theta_z}


def _drive(d: pb.DriveReport) -> dict[str, Any]:
    state = pb.DrivePowerState.Name(d.state).removeprefix("DRIVE_STATE_").replace("_", " ")
    return {
        "node_id": d.node_id,
        "label": d.label,
        "state": None if d.state == pb.DRIVE_STATE_UNKNOWN else state,  # None: no fresh statusword
        "position_known": d.position_known,
        "heartbeat_age_s": d.heartbeat_age_s if d.heartbeat_age_s >= 0 else None,
        "nmt_state": d.nmt_state or None,
        "quick_stop_option": d.quick_stop_option,
    }


def _model(m: pb.ModelRef) -> dict[str, str] | None:
    return {"name": m.name, "version": m.version, "digest": m.digest} if m.name else None


def state_json(s: pb.EdgeState) -> dict[str, Any]:
    stage = PB_TO_STAGE.get(s.stage)
    return {
        "mode": _name(s.mode, PB_TO_MODE) or "unknown",
        "stage": stage.value if stage else None,
        "stage_label": stage.label if stage else None,
        "fault": s.fault,
        "last_fallback": _name(s.last_fallback, PB_TO_REASON),
        "fallback_steps": s.fallback_steps,
        "server_alive": s.server_alive,
        "model": _model(s.model),
        "epoch": s.epoch,
        "seq": s.seq,
        "steps": s.steps,
        "setpoint": _joints(s.joints),
        # None: a drive's position report is not fresh, the actual position is unknown (never shown as 0).
        "actual": _joints(s.joints_actual) if s.joints_actual_known else None,
        "drives": [_drive(d) for d in s.drives],
    }


def executed_json(e: pb.ExecutedDecision) -> dict[str, Any]:
    decision = None
    if e.HasField("decision"):
        d = e.decision
        decision = {
            "target": _name(d.target, PB_TO_TARGET),
            "bbox": [d.bbox.x, d.bbox.y, d.bbox.w, d.bbox.h] if d.HasField("bbox") else None,
            "action": _name(d.action, PB_TO_ACTION),
            "model": _model(d.model),
        }
    return {
        "seq": e.seq,
        "epoch": e.epoch,
        "mode": _name(e.mode, PB_TO_MODE),
        "stage": _name(e.stage, PB_TO_STAGE),
        "requested_action": _name(e.requested_action, PB_TO_ACTION),
        # None: the drives were held (or quick-stopped), nothing moved.
        "executed_action": _name(e.executed_action, PB_TO_ACTION),
        "reason": _name(e.reason, PB_TO_REASON),
        "clamped": e.clamped,
        "decision": decision,
        "latency_ms": round(e.decision_latency_s * 1000, 3) if e.decision_latency_s > 0 else None,
    }


class CartWatch:
    """Subscribes to one cart's state, executed, camera (optional) and liveliness; see module doc."""

    def __init__(
        self,
        session: zenoh.Session,
        cart_id: str,
        limits: KinematicsConfig,
        *,
        state_timeout_s: float = 1.0,
        decision_deadline_s: float | None = None,
        camera: bool = True,
        on_change: Callable[[str], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.cart_id = cart_id
        self.limits = limits
        self.state_timeout_s = state_timeout_s
        self.decision_deadline_s = decision_deadline_s
        self._on_change = on_change
        self._clock = clock
        self._lock = threading.Lock()
        self._state: pb.EdgeState | None = None
        self._state_at: float | None = None
        self._states_seen = 0
        self._token = False
        self._step: pb.ExecutedDecision | None = None
        self._last: pb.ExecutedDecision | None = None
        self._last_at: float | None = None
        self._latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._fallbacks: Counter[str] = Counter()
        self._frame: tuple[PreviewTag, bytes, float] | None = None  # newest of any kind
        self._step_frame: tuple[PreviewTag, bytes, float] | None = None  # newest a step was decided on
        self._started = clock()
        self._decl: list[Any] = [
            session.declare_subscriber(keys.state(cart_id), self._on_state),
            session.declare_subscriber(keys.executed(cart_id), self._on_executed),
            session.liveliness().declare_subscriber(keys.alive_cart(cart_id), self._on_token, history=True),
        ]
        # The live servers, as every cart's pool sees them (edge_agent.pool.Members).
        self._servers = Members(session, keys.ALIVE_SERVERS, on_change=lambda *_: self._changed("alive"))
        if camera:
            self._decl.append(session.declare_subscriber(keys.camera(cart_id), self._on_frame))

    # ------------------------------------------------------------------ Zenoh callbacks
    def _changed(self, kind: str) -> None:
        if self._on_change is not None:
            try:
                self._on_change(kind)
            except Exception:  # Zenoh would swallow it; say so in our log instead
                log.exception("cart watch listener failed on %s", kind)

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            state = pb.EdgeState.FromString(sample.payload.to_bytes())
        except DecodeError:
            log.warning("ignored an EdgeState that does not parse")
            return
        with self._lock:
            self._state = state
            self._state_at = self._clock()
            self._states_seen += 1
        self._changed("state")

    def _on_executed(self, sample: zenoh.Sample) -> None:
        try:
            e = pb.ExecutedDecision.FromString(sample.payload.to_bytes())
        except DecodeError:
            log.warning("ignored an ExecutedDecision that does not parse")
            return
        with self._lock:
            self._last = e
            self._last_at = self._clock()
            if is_model_step(e):
                self._step = e
                if e.decision_latency_s > 0:
                    self._latencies.append(e.decision_latency_s * 1000)
            reason = PB_TO_REASON.get(e.reason)
            if reason is not None:
                self._fallbacks[reason.value] += 1
        self._changed("executed")

    def _on_frame(self, sample: zenoh.Sample) -> None:
        tag = PreviewTag.parse(sample.attachment.to_bytes() if sample.attachment is not None else None)
        if tag is None:
            log.warning("ignored a camera frame without a frame tag")
            return
        with self._lock:
            frame = (tag, sample.payload.to_bytes(), self._clock())
            self._frame = frame
            if tag.seq is not None:
                self._step_frame = frame
        self._changed("frame")

    def _on_token(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._token = sample.kind == zenoh.SampleKind.PUT
        self._changed("alive")

    # ------------------------------------------------------------------ reading
    def link(self) -> EdgeLink:
        with self._lock:
            age = None if self._state_at is None else self._clock() - self._state_at
            return edge_link(self._token, age, self.state_timeout_s)

    def state(self) -> pb.EdgeState | None:
        with self._lock:
            return self._state

    def latest_frame(self) -> tuple[PreviewTag, bytes, float] | None:
        """(tag, JPEG, receipt time on this process's monotonic clock) of the newest camera frame."""
        with self._lock:
            return self._frame

    def latest_step_frame(self) -> tuple[PreviewTag, bytes, float] | None:
        """The same of the newest frame a model step was decided on (its tag carries the step's seq)."""
        with self._lock:
            return self._step_frame

    def snapshot(self) -> dict[str, Any]:
        """Everything the console and the status table show, as plain JSON types."""
        with self._lock:
            now = self._clock()
            age = None if self._state_at is None else now - self._state_at
            link = edge_link(self._token, age, self.state_timeout_s)
            latencies = list(self._latencies)
            p50, p99 = percentile(latencies, 50), percentile(latencies, 99)
            lim = self.limits
            return {
                "type": "status",
                "cart_id": self.cart_id,
                "edge": {
                    "lost": link.lost,
                    "reason": link.reason,
                    "token_alive": self._token,
                    "state_age_s": None if age is None else round(age, 3),
                    "state_timeout_s": self.state_timeout_s,
                    "states_seen": self._states_seen,
                },
                "state": None if self._state is None else state_json(self._state),
                "servers": sorted(self._servers.members),
                "limits": {
                    "theta_x": [-lim.theta_x_limit_rad, lim.theta_x_limit_rad],
                    "theta_y": [-lim.theta_y_limit_rad, lim.theta_y_limit_rad],
                    "theta_z": [lim.theta_z_min_rad, lim.theta_z_max_rad],
                    # One command moves a joint at most this far: "near a limit" is within one step.
                    "max_step_rad": lim.max_step_rad,
                },
                "latency": {
                    "samples_ms": [round(v, 2) for v in latencies[-120:]],
                    "p50_ms": None if p50 is None else round(p50, 2),
                    "p99_ms": None if p99 is None else round(p99, 2),
                    "n": len(latencies),
                    "deadline_ms": None if self.decision_deadline_s is None else self.decision_deadline_s * 1000,
                },
                "fallbacks": dict(self._fallbacks),
                "watching_s": round(now - self._started, 1),
                "step": None if self._step is None else executed_json(self._step),
                "last_command": None if self._last is None else executed_json(self._last),
                "last_command_age_s": None if self._last_at is None else round(now - self._last_at, 3),
                "frame": None
                if self._frame is None
                else {
                    "frame_id": self._frame[0].frame_id,
                    "seq": self._frame[0].seq,
                    "age_s": round(now - self._frame[2], 3),
                    "bytes": len(self._frame[1]),
                },
                # The paper's focus region (Sec. III-B), drawn on the live view.
                "focus_radius_px": RuleConfig().focus_radius_px,
            }

    def close(self) -> None:
        """Undeclare everything (never from inside a Zenoh callback)."""
        for decl in self._decl:
            decl.undeclare()
        self._decl.clear()
        self._servers.close()
