"""The edge agent's configuration: ``EdgeConfig`` and its sections, loaded with ``services.config.load``.

The comment above a field is its documentation (``bilivla edge --set key=value`` takes any of them).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from services.cart import DEFAULT_DRIVES, DriveSpec
from services.config import ConfigError, ZenohConfig, require_positive
from services.signing import SigningKeyError, parse_server_keys


@dataclass
class CameraConfig:
    # shm (the shared-memory frame ring `bilivla capture` writes from the capture device), opencv (the
    # device itself) or file (a video file); a cart's config must name it (there is no default: only
    # `bilivla edge --sim` runs the simulated phantom, which writes a ring of its own).
    source: str = ""
    # OpenCV device index or path, for source = "opencv".
    device: str = "0"
    # Name of the frame ring, for source = "shm" (/dev/shm/<ring>; `bilivla capture --ring` writes it).
    ring: str = ""
    # Video file, for source = "file"; it loops at its end.
    path: str = ""
    fps: float = 30.0
    width: int = 640
    height: int = 480
    # A frame older than this (edge monotonic clock) is stale: the supervisor holds and faults.
    max_frame_age_s: float = 0.2
    # How long a step waits for a frame captured after the last motion command went to the drives, before
    # it decides on the newest frame anyway (counted in bilivla_edge_views_before_move_total). At a step
    # rate near the camera rate the newest frame often predates the last move, and a decision on a view
    # that does not show the last move repeats it: at 30 Hz the entry stage oscillated between opposite
    # bends (edge_agent.agent). 0: never wait. Long enough for the frame after next: when a step's capture →
    # command passes one frame period, the frame that shows its move comes two periods plus the camera's
    # latency after the one it used (~87 ms at 30 fps with the simulator's 20 ms). 30 Hz soaks, 60 s, idle:
    # at 50 ms 24.4 steps/s, 18.2 % of them on a view from before the last move; at 100 ms 20.1 steps/s,
    # 2.3 % (decisions on a view that shows the last move: 20.0 and 19.6 a second).
    view_after_move_wait_s: float = 0.1
    # How long the edge waits at start for the camera's first frame before refusing to start.
    first_frame_timeout_s: float = 10.0


@dataclass
class CanConfig:
    # python-can interface: socketcan on a real cart (socketcand for a CAN bus served over TCP); a cart's
    # config must name it (no default: `bilivla edge --sim` puts the simulated drives on "virtual").
    interface: str = ""
    channel: str = "bilivla-cart"
    bitrate: int = 1_000_000
    # Node id under which the master's heartbeat is produced (0x700 + id).
    master_node_id: int = 127
    # Heartbeat period both ways: the master's own and the drives' (0x1017). Each side gives the other
    # three periods (0x1016 on the drives, the master's watch of theirs) before it stops the cart, so a
    # dead or frozen edge stops the drives within 3 × this. Chosen from measured false trips on a loaded
    # machine (bench/heartbeat_soak.py; the margin is in docs/deploy.md): 50 ms tripped there.
    heartbeat_period_s: float = 0.1
    # SYNC period; drives send actual positions (TPDO1) on every SYNC.
    sync_period_s: float = 0.01
    # How long to wait for each drive when connecting before naming it as silent.
    connect_timeout_s: float = 2.0
    # Time a drive has to answer each SDO while the master configures it.
    sdo_timeout_s: float = 0.3
    # Quick stop option code written to every drive (0x605A) and read back: 2 ramps down and switches the
    # power stage off, where no set-point can re-enable it; 5–8 hold position in QUICK STOP ACTIVE, where
    # "enable operation" would (the master then sends such a drive nothing until an operator's enable).
    quick_stop_option: int = 2
    # SCHED_FIFO priority of the master's heartbeat and receive threads (0: normal scheduling); needs
    # CAP_SYS_NICE or an rtprio limit, a refusal is logged (deploy/cart/compose.yaml grants it).
    realtime_priority: int = 20
    drives: tuple[DriveSpec, ...] = DEFAULT_DRIVES
    # socketcand server for interface = "socketcand": a CAN bus served over TCP (the simulator's
    # sim.can_gateway on loopback, or socketcand on a remote CAN host).
    socketcand_host: str = "127.0.0.1"
    # TCP port of that server (29536 is socketcand's default).
    socketcand_port: int = 29536

    def validate(self) -> None:
        require_positive(self, "heartbeat_period_s", "sync_period_s", "connect_timeout_s", "sdo_timeout_s")
        heartbeat_ms = round(self.heartbeat_period_s * 1000)
        if heartbeat_ms < 1 or 3 * heartbeat_ms > 0xFFFF:  # the consumer time (0x1016) is 16 bits of ms
            raise ConfigError(f"can.heartbeat_period_s = {self.heartbeat_period_s} does not fit CiA 301 (1 ms .. 21 s)")
        if not 0 <= self.quick_stop_option <= 8:
            raise ConfigError(f"can.quick_stop_option must be a CiA 402 option code 0..8, not {self.quick_stop_option}")
        if not 0 <= self.realtime_priority <= 99:
            raise ConfigError(f"can.realtime_priority must be 0 (off) .. 99, not {self.realtime_priority}")
        if not 1 <= self.master_node_id <= 127 or self.master_node_id in {d.node_id for d in self.drives}:
            raise ConfigError(f"can.master_node_id must be a free node id 1..127, not {self.master_node_id}")


@dataclass
class KinematicsConfig:
    # Increment of a bend knob per bending action, rad (diagonals move both knobs by this).
    bend_step_rad: float = 0.06
    # Increment of the insertion roller per forward / backward action, rad.
    insertion_step_rad: float = 0.4
    # Joint limits, rad.
    theta_x_limit_rad: float = 1.2
    theta_y_limit_rad: float = 1.2
    theta_z_min_rad: float = -2.0
    theta_z_max_rad: float = 40.0
    # Largest change of any joint in one command, rad (rate limit).
    max_step_rad: float = 0.5


@dataclass
class SupervisorConfig:
    # Consecutive fallback retreats allowed before the supervisor holds and latches a fault.
    max_fallback_steps: int = 4
    # Total insertion retreat allowed in one fallback episode, roller rad.
    max_fallback_retreat_rad: float = 2.0
    # Wall contacts answered with a retreat in one stage (model-reported or seen locally); the next one
    # latches a fault (reason wall_contact_limit) instead. Reset by a new stage and by an operator reset.
    max_wall_contacts_per_stage: int = 12


@dataclass
class WallDetectorConfig:
    # Run the model-independent wall-contact detector at camera rate.
    enabled: bool = True
    # Fraction of the frame that must be saturated red tissue for contact (tissue over half the lens
    # already hides the lumen: the paper labels such occluded views wall contact too).
    red_fraction: float = 0.45
    # Below this variance of the Laplacian the view counts as blurred (pressed against tissue).
    max_sharpness: float = 60.0
    # Width the frame is downscaled to before the checks, pixels (speed; the decision needs no detail).
    analysis_width: int = 160
    # Red-out hues: from red up to this hue (degrees; 40 takes orange and the brown glow of a stone) …
    warm_hue_max_deg: float = 40.0
    # … and this far below 360 degrees (magenta-red).
    red_hue_wrap_deg: float = 20.0
    # Smallest HSV saturation (0–1) of a red-out pixel: mucosa at a normal distance is paler.
    min_saturation: float = 0.65
    # Smallest HSV value (0–1) of a red-out pixel: tissue on the lens is brightly lit.
    min_value: float = 0.25


@dataclass
class RecorderConfig:
    """The flight recorder (``edge_agent.recorder``): every step to MCAP, off the control thread."""

    # Record every step to MCAP files (a real cart should never turn this off).
    enabled: bool = True
    # Folder of the recordings, created if missing (a cart's config points it at its data disk).
    directory: str = "artifacts/recordings"
    # Start a new file once the current one holds this many bytes.
    rotate_bytes: int = 256 * 1024 * 1024
    # Start a new file after this many seconds.
    rotate_s: float = 900.0
    # A chunk is closed once it holds this many bytes (MCAP chunk_size) …
    chunk_size: int = 1024 * 1024
    # … and at the latest this many seconds after its first message: at most this much is lost when the
    # edge is killed (kill -9). At most 1 s, the promise of the issue.
    flush_period_s: float = 0.5
    # fsync the file after every chunk closed (in the writer thread, never the control thread): a power cut
    # then loses at most flush_period_s plus one fsync. Off, it can lose what the kernel had not written back.
    fsync: bool = True
    # Below this much free space on the recordings' file system, recording stops with an alarm (log
    # error, metric bilivla_edge_recorder_alarm); it resumes in a new file once 1.5 × this much (and at
    # least 64 MiB more) is free again.
    min_free_bytes: int = 512 * 1024 * 1024
    # Records waiting for the writer; when full the oldest is dropped and counted (never blocks the loop).
    queue_size: int = 2048
    # Chunk compression: zstd, lz4 or none.
    compression: str = "zstd"

    def validate(self) -> None:
        require_positive(self, "rotate_bytes", "rotate_s", "chunk_size", "flush_period_s", "queue_size")
        if self.flush_period_s > 1.0:
            raise ConfigError(
                f"recorder.flush_period_s must be at most 1 s (what a kill -9 may lose), not {self.flush_period_s}"
            )
        if self.min_free_bytes < 0:
            raise ConfigError(f"recorder.min_free_bytes must not be negative, not {self.min_free_bytes}")
        if self.compression not in ("zstd", "lz4", "none"):
            raise ConfigError(f"recorder.compression must be zstd, lz4 or none, not {self.compression!r}")
        if not self.directory:
            raise ConfigError("recorder.directory must name a folder")


@dataclass
class TelemetryConfig:
    # Camera preview for operators (bilivla/cart/<c>/camera): at most this many of the camera's frames a
    # second, in every mode (idle, paused, stepping), besides the frame of every model step.
    preview_fps: float = 15.0
    # JPEG quality of the preview frames (the frames of model steps go out as the model got them).
    preview_jpeg_quality: int = 70

    def validate(self) -> None:
        if self.preview_fps < 0:
            raise ConfigError(
                f"telemetry.preview_fps must not be negative (0 turns the preview off), not {self.preview_fps}"
            )
        if not 1 <= self.preview_jpeg_quality <= 100:
            raise ConfigError(f"telemetry.preview_jpeg_quality must be in 1..100, not {self.preview_jpeg_quality}")


@dataclass
class TrustConfig:
    """Which model servers' decisions this cart executes (``services.signing``)."""

    # Verify every decision's Ed25519 signature against the key pinned for the server that sent it,
    # before anything else reads the reply. Off only for a plain-TCP development setup: the edge then
    # logs a warning at start and exports bilivla_edge_decision_verification 0.
    verify_decisions: bool = True
    # Pinned servers, "<server id>:<Ed25519 public key, base64>" (`bilivla certs init` prints them).
    server_keys: list[str] = field(default_factory=list)
    # A TOML file with more of them (`server_keys = [...]`), read at start: `bilivla certs init DIR`
    # writes DIR/server-keys.toml for every server it issues.
    server_keys_file: str = ""

    def validate(self) -> None:
        try:
            parse_server_keys(self.server_keys)
        except SigningKeyError as exc:
            raise ConfigError(f"trust.server_keys: {exc}") from exc

    def pinned_keys(self) -> dict[str, Ed25519PublicKey]:
        """The pinned keys, ``server_keys`` and those of ``server_keys_file`` (read now, at the edge's
        start). Raises ``ConfigError`` naming the file or the entry, or when verification is on and no
        server is pinned (nothing could ever move the cart)."""
        if self.verify_decisions and not self.server_keys and not self.server_keys_file:
            raise ConfigError(
                "trust.verify_decisions is on but no model server is pinned: set trust.server_keys_file to "
                "the server-keys.toml of `bilivla certs init` (or list trust.server_keys), or set "
                "trust.verify_decisions = false for a plain-TCP development setup"
            )
        entries = list(self.server_keys)
        if self.server_keys_file:
            path = Path(self.server_keys_file)
            try:
                listed = tomllib.loads(path.read_text()).get("server_keys", [])
            except (OSError, tomllib.TOMLDecodeError) as exc:
                raise ConfigError(f"trust.server_keys_file {path}: {exc}") from exc
            if not isinstance(listed, list) or not all(isinstance(e, str) for e in listed):
                raise ConfigError(f"trust.server_keys_file {path}: server_keys must be a list of strings")
            entries += listed
        try:
            return parse_server_keys(entries)
        except SigningKeyError as exc:
            raise ConfigError(f"trust.server_keys: {exc}") from exc


def parse_accepted_model(entry: str) -> tuple[str, str]:
    """``"name/version@digest"`` → ("name/version", digest). Raises ``ConfigError``."""
    ref, _, digest = entry.partition("@")
    name, _, version = ref.partition("/")
    if not name or not version or "/" in version:
        raise ConfigError(f"accept_models entry {entry!r} must be name/version@digest, e.g. 'bilivla/1.2@<sha256>'")
    if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
        raise ConfigError(
            f"accept_models entry {entry!r} must pin the model's full digest (64 lowercase hex digits after '@'): "
            "`bilivla model status` prints it"
        )
    return ref, digest


@dataclass
class EdgeConfig:
    cart_id: str = "cart-1"
    # Inference pool the cart belongs to: its server is one of the pool's (edge_agent.pool).
    pool: str = "default"
    # Model decision rate, Hz (the paper runs at 2 Hz).
    step_hz: float = 2.0
    # Time from request to a valid decision before the supervisor falls back, seconds.
    decision_deadline_s: float = 0.25
    jpeg_quality: int = 85
    # Model versions whose decisions this cart executes, "name/version@digest" (the digest of the
    # version's manifest, as every Decision names it); a decision from any other version or digest is
    # refused (the supervisor falls back). Empty: any version a pinned server serves.
    accept_models: list[str] = field(default_factory=list)
    # SCHED_FIFO priority of every thread of the edge process (0: normal scheduling), below
    # can.realtime_priority: a thread that holds Python's interpreter lock while the OS runs another
    # process instead would delay the CAN heartbeat whatever its own priority (services/realtime.py).
    process_realtime_priority: int = 1
    # Prometheus /metrics port; 0 turns the exporter off.
    metrics_port: int = 9101
    metrics_host: str = "127.0.0.1"
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    can: CanConfig = field(default_factory=CanConfig)
    kinematics: KinematicsConfig = field(default_factory=KinematicsConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)
    wall_detector: WallDetectorConfig = field(default_factory=WallDetectorConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    trust: TrustConfig = field(default_factory=TrustConfig)

    def validate(self) -> None:
        self.zenoh.validate()
        self.can.validate()
        self.recorder.validate()
        self.telemetry.validate()
        self.trust.validate()
        require_positive(self, "step_hz", "decision_deadline_s")
        if not 0 <= self.process_realtime_priority < max(1, self.can.realtime_priority):
            raise ConfigError(
                f"process_realtime_priority ({self.process_realtime_priority}) must be 0, or below "
                f"can.realtime_priority ({self.can.realtime_priority}): the CAN threads must come first"
            )
        if self.decision_deadline_s >= 1.0 / self.step_hz:
            raise ConfigError(
                f"decision_deadline_s ({self.decision_deadline_s}) must be shorter than a step "
                f"(1/step_hz = {1.0 / self.step_hz:.3f} s)"
            )
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"jpeg_quality must be in 1..100, not {self.jpeg_quality}")
        for entry in self.accept_models:
            parse_accepted_model(entry)
