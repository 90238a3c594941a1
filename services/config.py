"""Typed configuration for every process, loaded from TOML and validated on load.

Each process has one dataclass tree (``EdgeConfig``, ``ServerConfig``, ``RouterConfig``); the comment
above a field is its documentation. ``load(path, EdgeConfig)`` reads a TOML file, refuses unknown keys
with a "did you mean …?" hint and checks types and ranges, so a typo in a cart's config is an error at
start, never a silently ignored setting. The environment is read only by the CLI, never here.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from services.cart import DEFAULT_DRIVES, DriveSpec


class ConfigError(ValueError):
    """A configuration file or value is invalid; the message names the key and what is expected."""


@dataclass
class TlsConfig:
    # PEM file of the CA that signs every host of this deployment.
    root_ca_certificate: str = ""
    # This host's certificate and private key (PEM).
    certificate: str = ""
    private_key: str = ""
    # Require the peer to present a certificate signed by root_ca_certificate (mTLS).
    enable_mtls: bool = True


@dataclass
class ZenohConfig:
    # peer, client or router.
    mode: str = "peer"
    # Endpoints to connect to, e.g. "tcp/127.0.0.1:7447".
    connect: list[str] = field(default_factory=list)
    # Endpoints to listen on.
    listen: list[str] = field(default_factory=list)
    # Multicast scouting; off unless a deployment wants discovery on a trusted LAN.
    scouting: bool = False
    # TLS settings, used by tls/ endpoints (the deployment turns them on).
    tls: TlsConfig = field(default_factory=TlsConfig)

    def validate(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ConfigError(f"zenoh.mode must be peer, client or router, not {self.mode!r}")
        if self.mode == "client" and not self.connect:
            raise ConfigError("zenoh.mode = 'client' needs at least one zenoh.connect endpoint (a router)")


@dataclass
class CameraConfig:
    # sim (the simulated phantom), opencv (a capture device) or file (a video file).
    source: str = "sim"
    # OpenCV device index or path, for source = "opencv".
    device: str = "0"
    # Video file, for source = "file"; it loops at its end.
    path: str = ""
    fps: float = 30.0
    width: int = 640
    height: int = 480
    # A frame older than this (edge monotonic clock) is stale: the supervisor holds and faults.
    max_frame_age_s: float = 0.2
    # How long the edge waits at start for the camera's first frame before refusing to start.
    first_frame_timeout_s: float = 10.0


@dataclass
class CanConfig:
    # python-can interface: socketcan on a real cart, virtual for the simulator and tests.
    interface: str = "virtual"
    channel: str = "bilivla-cart"
    bitrate: int = 1_000_000
    # Node id under which the master's heartbeat is produced (0x700 + id).
    master_node_id: int = 127
    # Master heartbeat period; each drive's consumer time (0x1016) is three of these.
    heartbeat_period_s: float = 0.05
    # SYNC period; drives send actual positions (TPDO1) on every SYNC.
    sync_period_s: float = 0.01
    # How long to wait for each drive when connecting before naming it as silent.
    connect_timeout_s: float = 2.0
    # Time a drive has to answer each SDO while the master configures it.
    sdo_timeout_s: float = 0.3
    drives: tuple[DriveSpec, ...] = DEFAULT_DRIVES
    # socketcand server for interface = "socketcand": a CAN bus served over TCP (the simulator's
    # sim.can_gateway on loopback, or socketcand on a remote CAN host).
    socketcand_host: str = "127.0.0.1"
    # TCP port of that server (29536 is socketcand's default).
    socketcand_port: int = 29536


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
    # edge is killed (kill -9, not power loss: no fsync). At most 1 s, the promise of the issue.
    flush_period_s: float = 0.5
    # Below this much free space on the recordings' file system, recording stops with an alarm (log
    # error, metric bilivla_edge_recorder_alarm); it resumes in a new file once 1.5 × this much (and at
    # least 64 MiB more) is free again.
    min_free_bytes: int = 512 * 1024 * 1024
    # Records waiting for the writer; when full the oldest is dropped and counted (never blocks the loop).
    queue_size: int = 2048
    # Chunk compression: zstd, lz4 or none.
    compression: str = "zstd"

    def validate(self) -> None:
        _positive(self, "rotate_bytes", "rotate_s", "chunk_size", "flush_period_s", "queue_size")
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
class EdgeConfig:
    cart_id: str = "cart-1"
    # Inference pool the cart queries: bilivla/infer/<pool>.
    pool: str = "default"
    # Model decision rate, Hz (the paper runs at 2 Hz).
    step_hz: float = 2.0
    # Time from request to a valid decision before the supervisor falls back, seconds.
    decision_deadline_s: float = 0.25
    jpeg_quality: int = 85
    # Model versions ("name/version") whose decisions this cart executes; any other version's decision
    # is invalid (the supervisor falls back). Empty: any version the pool serves.
    accept_models: list[str] = field(default_factory=list)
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

    def validate(self) -> None:
        self.zenoh.validate()
        self.recorder.validate()
        _positive(self, "step_hz", "decision_deadline_s")
        if self.decision_deadline_s >= 1.0 / self.step_hz:
            raise ConfigError(
                f"decision_deadline_s ({self.decision_deadline_s}) must be shorter than a step "
                f"(1/step_hz = {1.0 / self.step_hz:.3f} s)"
            )
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"jpeg_quality must be in 1..100, not {self.jpeg_quality}")
        for ref in self.accept_models:
            name, _, version = ref.partition("/")
            if not name or not version or "/" in version:
                raise ConfigError(f"accept_models entry {ref!r} must be name/version, e.g. 'bilivla/1.2'")


@dataclass
class ServerConfig:
    server_id: str = "server-1"
    pool: str = "default"
    # Backend by name: reference (the classical baseline) or qwen-vl (a local Qwen-VL checkpoint).
    backend: str = "reference"
    # qwen-vl: the checkpoint directory (safetensors, loaded offline) and an optional LoRA adapter.
    model: str = ""
    adapter: str = ""
    # qwen-vl: "cuda", "cpu" or empty for CUDA when available; dtype empty for bf16 on CUDA, fp32 on CPU.
    device: str = ""
    dtype: str = ""
    # Largest micro-batch the engine hands the backend at once.
    max_batch_size: int = 8
    # How long the engine waits to fill a batch once a request is queued, seconds.
    batch_window_s: float = 0.0
    # Without a window: how long the engine waits for the carts of the previous batch to resubmit, seconds.
    cohort_wait_s: float = 0.002
    # Most requests that may wait (one per cart); past it a request is refused at once as overloaded.
    max_queue: int = 64
    # HTTP API and /metrics port; 0 turns HTTP off.
    http_port: int = 0
    http_host: str = "127.0.0.1"
    # Model registry root (versions packed with `bilivla model pack`); empty: no remote model operations.
    registry: str = ""
    # Version to serve at start ("name/version" in the registry); empty: the backend/model above.
    version: str = ""
    # Synthetic decisions a version serves after loading, before it counts as loaded.
    warm_up_decisions: int = 3
    # Bearer token of the HTTP admin routes; empty: read BILIVLA_ADMIN_TOKEN, and if that is unset too
    # the admin routes answer 503 (never open without a token).
    admin_token: str = ""
    # A cart's EdgeState older than this no longer counts when guarding activation, seconds.
    cart_state_stale_s: float = 2.0
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)

    def validate(self) -> None:
        self.zenoh.validate()
        _positive(self, "max_batch_size", "max_queue", "warm_up_decisions", "cart_state_stale_s")
        if self.version and not self.registry:
            raise ConfigError(f"version = {self.version!r} needs registry = the registry directory")
        if self.backend in ("qwen-vl", "il-cnn") and not self.model and not self.version:
            raise ConfigError(f"backend {self.backend!r} needs model = the model directory (--model DIR)")

    def backend_options(self) -> dict[str, object]:
        """Constructor arguments of the chosen backend."""
        if self.backend == "il-cnn":
            return {"model_dir": self.model, "device": self.device or None}
        if self.backend != "qwen-vl":
            return {}
        return {
            "model_dir": self.model,
            "adapter_dir": self.adapter or None,
            "device": self.device or None,
            "dtype": self.dtype or None,
        }


@dataclass
class RouterConfig:
    zenoh: ZenohConfig = field(default_factory=lambda: ZenohConfig(mode="router", listen=["tcp/127.0.0.1:7447"]))

    def validate(self) -> None:
        self.zenoh.validate()


def _positive(obj: Any, *names: str) -> None:
    for name in names:
        if getattr(obj, name) <= 0:
            raise ConfigError(f"{name} must be positive, not {getattr(obj, name)}")


T = TypeVar("T")


def load(path: str | Path | None, cls: type[T], overrides: dict[str, Any] | None = None) -> T:
    """Load ``cls`` from a TOML file (``None``: defaults), apply dotted overrides, validate."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {p} does not exist")
        try:
            data = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: not valid TOML: {exc}") from exc
    for dotted, value in (overrides or {}).items():
        node = data
        *parents, leaf = dotted.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    config = from_dict(cls, data)
    validate = getattr(config, "validate", None)
    if validate is not None:
        validate()
    return config


def from_dict(cls: type[T], data: dict[str, Any], where: str = "") -> T:
    """Build a dataclass from nested dicts, refusing unknown keys and wrong types."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'config'} must be a table, not {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{where}{key}"
        if key not in fields:
            close = difflib.get_close_matches(key, list(fields), n=1)
            hint = f" Did you mean {where}{close[0]!r}?" if close else ""
            raise ConfigError(f"unknown config key {name!r}.{hint}")
        kwargs[key] = _convert(hints[key], value, name)
    return cls(**kwargs)


def _convert(hint: Any, value: Any, name: str) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, f"{name}.")  # type: ignore[arg-type]
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{name} must be a list, not {type(value).__name__}")
        (item,) = typing.get_args(hint)[:1]
        items = [_convert(item, v, f"{name}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin in (typing.Union, types.UnionType):
        raise ConfigError(f"{name}: union types are not supported in config")
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint in (int, float, str, bool) and not (
        isinstance(value, hint) and not (hint is int and isinstance(value, bool))
    ):
        raise ConfigError(f"{name} must be {hint.__name__}, not {value!r}")
    return value
