"""The model server's configuration: ``ServerConfig``, loaded with ``services.config.load``.

The comment above a field is its documentation (``bilivla serve --set key=value`` takes any of them).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from model_server.backends.base import BackendError, backend_spec
from model_server.frame_check import FrameLimits
from services.config import ConfigError, ZenohConfig, require_positive


@dataclass
class ServerConfig:
    server_id: str = "server-1"
    pool: str = "default"
    # Backend by name in model_server/backends/base.py:BACKENDS: reference (the classical baseline),
    # qwen-vl (a local Qwen-VL checkpoint), il-cnn (the imitation-learning baseline), and the
    # evaluation's baselines oracle, always-forward and majority (model = a dataset).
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
    # Largest frame accepted by every front end (Zenoh and HTTP), bytes of JPEG; past it the request is
    # refused at once (DECISION_BAD_REQUEST over Zenoh, 413 over HTTP).
    max_frame_bytes: int = 4 * 1024 * 1024
    # Largest frame accepted, pixels as the JPEG's header declares them (read before any decoding, so a
    # decompression bomb costs microseconds): 4096×4096.
    max_frame_pixels: int = 4096 * 4096
    # Ed25519 key that signs every Decision (PEM from `bilivla certs init DIR`: DIR/server-<id>-decision-key.pem;
    # carts pin its public key). Empty: decisions go out unsigned (development only), which every cart
    # that verifies refuses; the server says so at start.
    signing_key: str = ""
    # HTTP API and /metrics port; 0 turns HTTP off.
    http_port: int = 0
    # Loopback by default. Beyond loopback the server refuses to start without TLS (the two files below)
    # and a token (api_token or admin_token): plain HTTP would carry tokens and decisions in the clear.
    http_host: str = "127.0.0.1"
    # HTTPS for the API: a PEM certificate and its key (e.g. server-<id>.pem of `bilivla certs init`).
    http_tls_cert: str = ""
    http_tls_key: str = ""
    # Bearer token of the inference routes (everything under /v1/ but the adapter routes, which take the
    # admin token); empty: the admin token guards them when one is set, and they are open when none is.
    api_token: str = ""
    # Model registry root (versions packed with `bilivla model pack`); empty: no remote model operations.
    registry: str = ""
    # Version to serve at start ("name/version" in the registry); empty: the backend/model above.
    version: str = ""
    # Synthetic decisions a version serves after loading, before it counts as loaded.
    warm_up_decisions: int = 3
    # Bearer token of the HTTP admin routes; empty: `bilivla serve` takes BILIVLA_ADMIN_TOKEN, and if that
    # is unset too the admin routes answer 503 (never open without a token).
    admin_token: str = ""
    # A cart's EdgeState older than this no longer counts when guarding activation, seconds.
    cart_state_stale_s: float = 2.0
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)

    def validate(self) -> None:
        self.zenoh.validate()
        require_positive(
            self,
            "max_batch_size",
            "max_queue",
            "warm_up_decisions",
            "cart_state_stale_s",
            "max_frame_bytes",
            "max_frame_pixels",
        )
        if self.version and not self.registry:
            raise ConfigError(f"version = {self.version!r} needs registry = the registry directory")
        try:
            spec = backend_spec(self.backend)
        except BackendError as exc:
            raise ConfigError(f"backend: {exc}") from exc
        if spec.needs_model and not self.model and not self.version:
            raise ConfigError(f"backend {self.backend!r} needs model = the model directory (--model DIR)")

    def frame_limits(self) -> FrameLimits:
        return FrameLimits(max_bytes=self.max_frame_bytes, max_pixels=self.max_frame_pixels)

    def backend_options(self) -> dict[str, object]:
        """Constructor arguments of the chosen backend: the model settings its registry entry takes."""
        values: dict[str, object] = {
            "model_dir": self.model,
            "adapter_dir": self.adapter or None,
            "device": self.device or None,
            "dtype": self.dtype or None,
            "zenoh": self.zenoh,  # the oracle asks the simulator for the ground truth over the server's Zenoh
        }
        return {name: values[name] for name in backend_spec(self.backend).options}
