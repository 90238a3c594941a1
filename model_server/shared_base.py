"""One base for every adapter version of it: qwen-vl versions on the same base checkpoint share its weights.

As vLLM and S-LoRA serve many LoRAs on one base, ``BasePool`` holds one loaded ``QwenVLBackend`` per base
checkpoint (keyed by its resolved folder, device and dtype) and each version is an ``AdapterView`` on it:
loading a version whose base is already held loads only its adapter (for an 8B base in bf16, megabytes
beside 17 GB), unloading it deletes only its adapter, and the base goes when its last version does.
Activating, shadowing and rolling back switch which view the engine calls, so they cost nothing.

The base's modules are shared state: which adapter is active, and peft injecting or deleting an adapter.
Every use of a base — a batch, a warm-up, adding or deleting an adapter — holds that base's lock, so a view
switches to its adapter on the thread that runs the batch, between batches, and a load beside a serving
version waits at most one batch for each of its steps (the serving batch waits at most one warm-up decision).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from model_server.backends.base import Backend, BackendError, BackendRequest, BackendResult, ModelInfo

if TYPE_CHECKING:  # imported when a view is made: a server without the VLA stack never imports torch
    from model_server.backends.qwen_vl import QwenVLBackend

BaseKey = tuple[str, str, str]  # resolved base folder, device, dtype


@dataclass(slots=True)
class _Base:
    backend: QwenVLBackend
    lock: threading.RLock = field(default_factory=threading.RLock)
    views: int = 0  # views whose load() succeeded and that have not been unloaded
    loaded: bool = False


class BasePool:
    """The bases held by one server (``ModelHost`` and the startup version use the same pool)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._bases: dict[BaseKey, _Base] = {}
        self._slots = 0

    def view(
        self, model_dir: str, adapter_dir: str | None = None, device: str | None = None, dtype: str | None = None
    ) -> AdapterView:
        """A version of ``model_dir`` with ``adapter_dir`` (None: the base alone); loads nothing yet."""
        from model_server.backends.qwen_vl import QwenVLBackend

        probe = QwenVLBackend(model_dir, device=device, dtype=dtype)  # resolves the default device and dtype
        key = (str(Path(model_dir).resolve()), str(probe.device), str(probe.dtype))
        with self._lock:
            if key not in self._bases:
                self._bases[key] = _Base(probe)
            self._slots += 1
            slot = f"v{self._slots:04d}"
        return AdapterView(self, key, adapter_dir, slot)

    def _base(self, key: BaseKey) -> _Base:
        with self._lock:
            return self._bases[key]

    def _acquire(self, key: BaseKey) -> _Base:
        base = self._base(key)
        with base.lock:
            if not base.loaded:
                base.backend.load()
                base.loaded = True
            base.views += 1
        return base

    def _release(self, key: BaseKey) -> None:
        base = self._base(key)
        with base.lock:
            base.views -= 1
            if base.views > 0:
                return
            base.backend.unload()
            base.loaded = False
        with self._lock:
            if self._bases.get(key) is base and not base.loaded:
                del self._bases[key]

    def bases(self) -> list[QwenVLBackend]:
        """The loaded bases (one per base checkpoint, however many versions use it)."""
        with self._lock:
            return [b.backend for b in self._bases.values() if b.loaded]


class AdapterView(Backend):
    """One version on a shared base: its adapter (or none) on the base ``BasePool`` holds."""

    name = "qwen-vl"
    generates_tokens = True

    def __init__(self, pool: BasePool, key: BaseKey, adapter_dir: str | None, slot: str) -> None:
        self.pool, self.key, self.adapter_dir, self.slot = pool, key, adapter_dir, slot
        self._loaded = False

    @property
    def base(self) -> QwenVLBackend:
        return self.pool._base(self.key).backend

    @property
    def model(self) -> ModelInfo:
        return self.base.model  # VersionedBackend names the manifest's version instead

    def load(self) -> None:
        """Load the base if no other version holds it, then this version's adapter beside the others."""
        if self._loaded:
            return
        base = self.pool._acquire(self.key)
        try:
            with base.lock:
                if self.adapter_dir is not None:
                    base.backend.load_adapter(self.adapter_dir, self.slot, activate=False)
        except BaseException:
            self.pool._release(self.key)
            raise
        self._loaded = True

    def infer_batch(self, requests: Sequence[BackendRequest]) -> list[BackendResult]:
        if not self._loaded:
            raise BackendError(f"the version on {self.key[0]} is not loaded (or was unloaded)")
        base = self.pool._base(self.key)
        with base.lock:
            return base.backend.infer_with_adapter(requests, self.slot if self.adapter_dir is not None else None)

    def unload(self) -> None:
        """Delete this version's adapter; the base goes with its last version."""
        if not self._loaded:
            return
        self._loaded = False
        base = self.pool._base(self.key)
        with base.lock:
            if self.adapter_dir is not None:
                base.backend.delete_adapter(self.slot)
        self.pool._release(self.key)
