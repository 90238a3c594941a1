"""The edge agent's Prometheus metrics (``bilivla_edge_*``), on an injected ``CollectorRegistry``."""

from __future__ import annotations

from collections.abc import Iterable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from services.domain import FallbackReason, Mode
from services.metrics import latency_buckets

MODE_VALUES: dict[Mode, int] = {m: i for i, m in enumerate(Mode)}
# Around the frame periods of 60, 30 and 15 fps, finer where a 30 fps step's budget runs out.
FRAME_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.0167, 0.02, 0.025, 0.03, 0.0333, 0.04, 0.05, 0.0667, 0.1, 0.2, 0.5)


class EdgeMetrics:
    def __init__(self, registry: CollectorRegistry, deadline_s: float) -> None:
        self.registry = registry
        self.decision_latency = Histogram(
            "bilivla_edge_decision_latency_seconds",
            "Time from sending an Observation to holding a valid Decision (misses are observed at the deadline).",
            buckets=latency_buckets(deadline_s),
            registry=registry,
        )
        self.fallbacks = Counter(
            "bilivla_edge_fallback_total",
            "Supervisor fallbacks and overrides, by reason.",
            ["reason"],
            registry=registry,
        )
        # Every reason from 0, so that increase() in an alert sees the first one too (a series that
        # appears at 1 has no increase).
        for reason in FallbackReason:
            self.fallbacks.labels(reason=reason.value)
        self.actions = Counter(
            "bilivla_edge_actions_total", "Actions sent to the drives, by action.", ["action"], registry=registry
        )
        self.frame_age = Gauge(
            "bilivla_edge_frame_age_seconds", "Age of the frame the last request was built from.", registry=registry
        )
        self.mode = Gauge(
            "bilivla_edge_mode",
            "Supervisor mode: " + ", ".join(f"{v}={m.value}" for m, v in MODE_VALUES.items()),
            registry=registry,
        )
        self.discarded_replies = Counter(
            "bilivla_edge_discarded_replies_total",
            "Replies discarded, by reason: unsigned or not signed by a pinned server (unauthenticated), not "
            "for the outstanding request or frame, invalid, a second different decision (conflicting_replies).",
            ["reason"],
            registry=registry,
        )
        self.duplicate_replies = Counter(
            "bilivla_edge_duplicate_replies_total",
            "Second replies identical to the decision already held for the request (counted and ignored).",
            registry=registry,
        )
        self.request_retries = Counter(
            "bilivla_edge_request_retries_total",
            "Requests sent a second time because the first query ended without any reply.",
            registry=registry,
        )
        self.decision_verification = Gauge(
            "bilivla_edge_decision_verification",
            "1 when every decision must carry a pinned server's signature, 0 when verification is off (development).",
            registry=registry,
        )
        self.clamped = Counter(
            "bilivla_edge_clamped_commands_total", "Commands clamped by joint or rate limits.", registry=registry
        )
        self.can_errors = Counter(
            "bilivla_edge_can_errors_total", "Errors from the CANopen master (EMCY, send failures).", registry=registry
        )
        self.steps = Counter("bilivla_edge_steps_total", "Model decision steps taken.", registry=registry)
        self.views_before_move = Counter(
            "bilivla_edge_views_before_move_total",
            "Model steps decided on a frame captured before the previous motion command went to the drives "
            "(no newer frame within camera.view_after_move_wait_s): a camera slower than the step rate.",
            registry=registry,
        )
        # Whether the frame after a step can show its move: capture → command must stay under one frame
        # period (33 ms at 30 fps); the camera's own latency is the first part of it.
        self.camera_latency = Histogram(
            "bilivla_edge_camera_latency_seconds",
            "From a model step's frame's capture stamp to its arrival at the edge (the camera's own latency).",
            buckets=FRAME_BUCKETS,
            registry=registry,
        )
        self.capture_to_command = Histogram(
            "bilivla_edge_capture_to_command_seconds",
            "From a model step's frame's capture stamp to its command going to the drives: under one frame "
            "period, the next frame can show the move; over it, the next step waits a frame more.",
            buckets=FRAME_BUCKETS,
            registry=registry,
        )
        self.frames_between_steps = Histogram(
            "bilivla_edge_frames_between_steps",
            "Camera frames from one model step's frame to the next's (1: a step on every frame; 2: a frame "
            "went by because it was captured before the step's move; 0: two steps on one frame).",
            buckets=(0, 1, 2, 3, 5, 10),
            registry=registry,
        )
        self.drive_faults = Counter(
            "bilivla_edge_drive_faults_total",
            "Faults the CANopen master latched, by node id ('master' for its own heartbeat) and kind "
            "(emcy, state, heartbeat, no_status, nmt, master).",
            ["node", "kind"],
            registry=registry,
        )

    def expect_drive_faults(self, nodes: Iterable[str], kinds: Iterable[str]) -> None:
        """Start every (node, kind) of ``drive_faults`` at 0, so that the first fault is an increase."""
        for node in nodes:
            for kind in kinds:
                self.drive_faults.labels(node=node, kind=kind)
