"""Model versions on a running server: list, load, activate, roll back, unload and shadow.

``ModelHost.execute(ModelCommand) -> ModelStatus`` is the one entry point; the Zenoh admin queryable
(``model_server/admin.py``), the HTTP admin routes and the CLI all go through it, one operation at a
time. What each operation guarantees:

* **load** verifies every digest of the version's manifest (``model_server/registry.py``) before a
  weight is read, builds its own backend beside the active one (each loaded version holds its own
  weights: for an 8B base in bf16 that is about 17 GB of GPU memory per loaded version), loads it and
  warms it up with N synthetic decisions. Only then does it count as loaded.
* **activate** swaps the engine's backend between batches (``Engine.swap``): a batch in flight
  finishes on the old version, the next one runs on the new one, and every Decision names the
  version that computed it. Refused while a cart reports itself autonomous (or in fallback) unless
  forced. The version it replaces becomes the rollback target.
* **rollback** activates the previous version (same guard).
* **unload** frees a loaded version that is neither active nor the last rollback target unless
  asked twice (``force``), after the engine has released it.
* **shadow** runs a loaded version on the same live requests after the active one has replied and
  tallies agreement (``model_server/shadow.py``); its decisions never reach a cart.

A refused operation changes nothing and says why (``ModelStatus.ok = False``, ``error``). Every
operation is logged with who asked for it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import zenoh

from model_server.backends.base import (
    Backend,
    BackendError,
    BackendRequest,
    BackendResult,
    ModelInfo,
    backend_spec,
    create_backend,
)
from model_server.engine import Engine
from model_server.registry import Manifest, Registry, RegistryError, backend_options, verify
from protos import pb
from services import keys
from services.domain import Mode
from services.wire import PB_TO_MODE

log = logging.getLogger(__name__)


class AdminError(RuntimeError):
    """An operation that cannot be done as asked (unknown version, not loaded, guard)."""


class VersionedBackend(Backend):
    """A registry version's backend: named in Decisions by the manifest's name, version and digest."""

    def __init__(self, inner: Backend, manifest: Manifest) -> None:
        self.inner = inner
        self.manifest = manifest
        self.name = inner.name
        self._info = ModelInfo(manifest.name, manifest.version, manifest.digest)

    @property
    def model(self) -> ModelInfo:
        return self._info

    def load(self) -> None:
        self.inner.load()

    def infer_batch(self, requests: Sequence[BackendRequest]) -> list[BackendResult]:
        return self.inner.infer_batch(requests)

    def warm_up(self, decisions: int = 3) -> None:
        self.inner.warm_up(decisions)

    def unload(self) -> None:
        self.inner.unload()


def ref_of(model: ModelInfo) -> str:
    return f"{model.name}/{model.version}"


def model_ref(model: ModelInfo | None) -> pb.ModelRef:
    if model is None:
        return pb.ModelRef()
    return pb.ModelRef(name=model.name, version=model.version, digest=model.digest)


def open_version(registry: Registry, ref: str, device: str | None = None, dtype: str | None = None) -> VersionedBackend:
    """Verify ``ref``'s files and build (not load) its backend. Raises ``RegistryError``/``BackendError``."""
    manifest = registry.get(ref)
    verify(manifest, registry.root)
    options = backend_options(manifest, registry.root)
    taken = backend_spec(manifest.backend).options
    options |= {name: value for name, value in {"device": device, "dtype": dtype}.items() if name in taken}
    return VersionedBackend(create_backend(manifest.backend, **options), manifest)


@dataclass(slots=True)
class _Loaded:
    backend: Backend
    load_s: float


class MovingCarts:
    """The last EdgeState of every cart, to know which carts are moving under the model (swapping the
    model under a moving cart needs force)."""

    def __init__(self, session: zenoh.Session, stale_s: float = 2.0) -> None:
        self.stale_s = stale_s
        self._lock = threading.Lock()
        self._carts: dict[str, tuple[Mode, float]] = {}
        self._subscriber = session.declare_subscriber(keys.ALL_CART_STATES, self._on_state)

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            state = pb.EdgeState.FromString(sample.payload.to_bytes())
        except Exception:
            return
        with self._lock:
            self._carts[state.cart_id] = (PB_TO_MODE.get(state.mode, Mode.IDLE), time.monotonic())

    def moving(self) -> list[str]:
        """Carts whose last state, at most ``stale_s`` old, is autonomous or fallback."""
        now = time.monotonic()
        with self._lock:
            return sorted(c for c, (mode, t) in self._carts.items() if mode.moves and now - t <= self.stale_s)

    def close(self) -> None:
        self._subscriber.undeclare()


class ModelHost:
    def __init__(
        self,
        engine: Engine,
        registry: Registry | None,
        server_id: str,
        *,
        device: str | None = None,
        dtype: str | None = None,
        warm_up: int = 3,
        carts: MovingCarts | None = None,
    ) -> None:
        self.engine = engine
        self.registry = registry
        self.server_id = server_id
        self.device, self.dtype = device, dtype
        self.warm_up = warm_up
        self.carts = carts
        self._lock = threading.Lock()
        startup = engine.backend
        self._loaded: dict[str, _Loaded] = {ref_of(startup.model): _Loaded(startup, 0.0)}
        self._previous: str | None = None

    # --- the entry point ------------------------------------------------------------------------

    def execute(self, command: pb.ModelCommand) -> pb.ModelStatus:
        op = pb.ModelOp.Name(command.op).removeprefix("MODEL_OP_").lower()
        who = command.requested_by or "unknown"
        handlers = {
            pb.MODEL_OP_LIST: lambda: "",
            pb.MODEL_OP_STATUS: lambda: "",
            pb.MODEL_OP_LOAD: lambda: self._load(command.version, command.warm_up or self.warm_up),
            pb.MODEL_OP_ACTIVATE: lambda: self._activate(command.version, command.force),
            pb.MODEL_OP_ROLLBACK: lambda: self._rollback(command.force),
            pb.MODEL_OP_UNLOAD: lambda: self._unload(command.version, command.force),
            pb.MODEL_OP_SHADOW: lambda: self._shadow(command.version, command.stop),
        }
        handler = handlers.get(command.op)
        if handler is None:
            return self._status(ok=False, error=f"unknown model operation {command.op}")
        if command.op in (pb.MODEL_OP_LIST, pb.MODEL_OP_STATUS):
            return self._status(ok=True)  # read-only: answers even while a long load holds the lock
        with self._lock:
            try:
                status = self._status(ok=True, message=handler())
            except (AdminError, RegistryError, BackendError) as exc:
                status = self._status(ok=False, error=str(exc))
        outcome = status.message if status.ok else f"refused: {status.error}"
        log.info("model %s %s asked by %s: %s", op, command.version or "-", who, outcome)
        return status

    # --- operations (under the lock) ------------------------------------------------------------

    def _find(self, ref: str) -> str:
        """The loaded key for ``ref`` ("name/version" or a unique version)."""
        if ref in self._loaded:
            return ref
        matches = [key for key in self._loaded if key.split("/", 1)[1] == ref]
        if len(matches) == 1:
            return matches[0]
        loaded = ", ".join(sorted(self._loaded))
        if len(matches) > 1:
            raise AdminError(f"{ref!r} is ambiguous among the loaded versions ({loaded}): say name/version")
        raise AdminError(f"{ref!r} is not loaded (loaded: {loaded}): load it first")

    def _load(self, ref: str, warm_up: int) -> str:
        if not ref:
            raise AdminError("load needs a version (name/version)")
        if self.registry is None:
            raise AdminError("this server has no model registry (set registry = DIR in its config)")
        manifest = self.registry.get(ref)
        key = f"{manifest.name}/{manifest.version}"
        if key in self._loaded:
            return f"{key} is already loaded"
        started = time.perf_counter()
        backend = open_version(self.registry, key, self.device, self.dtype)
        backend.load()
        try:
            backend.warm_up(warm_up)
        except BaseException:
            backend.unload()
            raise
        load_s = time.perf_counter() - started
        self._loaded[key] = _Loaded(backend, load_s)
        return f"loaded {key} in {load_s:.2f} s ({warm_up} warm-up decisions)"

    def _guard(self, force: bool, what: str) -> None:
        moving = self.carts.moving() if self.carts is not None else []
        if moving and not force:
            raise AdminError(
                f"cannot {what} while {', '.join(moving)} {'is' if len(moving) == 1 else 'are'} autonomous: "
                "pause the cart(s) first, or force"
            )

    def _activate(self, ref: str, force: bool) -> str:
        if not ref:
            raise AdminError("activate needs a version (name/version)")
        key = self._find(ref)
        active = ref_of(self.engine.backend.model)
        if key == active:
            return f"{key} is already active"
        self._guard(force, f"activate {key}")
        self.engine.swap(self._loaded[key].backend)
        self._previous = active
        return f"activated {key} (rollback: {active})"

    def _rollback(self, force: bool) -> str:
        if self._previous is None or self._previous not in self._loaded:
            raise AdminError("nothing to roll back to: no previous version is loaded")
        target, active = self._previous, ref_of(self.engine.backend.model)
        self._guard(force, f"roll back to {target}")
        self.engine.swap(self._loaded[target].backend)
        self._previous = active
        return f"rolled back to {target} (from {active})"

    def _unload(self, ref: str, force: bool) -> str:
        key = self._find(ref)
        if key == ref_of(self.engine.backend.model):
            raise AdminError(f"{key} is active: activate another version before unloading it")
        if key == self._previous and not force:
            raise AdminError(f"{key} is the rollback target: force to unload it anyway")
        backend = self._loaded[key].backend
        if self.engine.shadow is backend:
            self.engine.set_shadow(None)
        if not self.engine.release(backend):
            raise AdminError(f"{key} is still in use by a batch after 30 s: not unloaded")
        del self._loaded[key]
        if key == self._previous:
            self._previous = None
        backend.unload()
        return f"unloaded {key}"

    def _shadow(self, ref: str, stop: bool) -> str:
        if stop:
            current = self.engine.shadow
            self.engine.set_shadow(None)
            return f"stopped shadowing {ref_of(current.model)}" if current is not None else "no shadow was running"
        key = self._find(ref)
        if key == ref_of(self.engine.backend.model):
            raise AdminError(f"{key} is the active version: shadow a different one")
        self.engine.set_shadow(self._loaded[key].backend)
        return f"shadowing {key} on live requests (its decisions are compared, never returned)"

    # --- status ---------------------------------------------------------------------------------

    def _status(self, ok: bool, error: str = "", message: str = "") -> pb.ModelStatus:
        active = self.engine.backend.model
        shadow = self.engine.shadow
        status = pb.ModelStatus(
            ok=ok,
            error=error,
            message=message,
            server_id=self.server_id,
            active=model_ref(active),
            shadow=model_ref(shadow.model if shadow is not None else None),
        )
        if self._previous is not None and self._previous in self._loaded:
            status.previous.CopyFrom(model_ref(self._loaded[self._previous].backend.model))
        tally = self.engine.shadow_tally
        if tally is not None:
            status.shadow_report.CopyFrom(tally.report())
        status.versions.extend(self._versions(active, shadow))
        if self.registry is not None:
            status.problems.extend(self.registry.problems())
        return status

    def _versions(self, active: ModelInfo, shadow: Backend | None) -> list[pb.ModelVersion]:
        rows: dict[str, pb.ModelVersion] = {}
        for manifest in self.registry.versions() if self.registry is not None else []:
            row = pb.ModelVersion(
                ref=pb.ModelRef(name=manifest.name, version=manifest.version, digest=manifest.digest),
                backend=manifest.backend,
                state=pb.VERSION_STATE_AVAILABLE,
                created=manifest.created,
                notes=manifest.notes,
            )
            if manifest.evaluation:
                row.has_evaluation = True
                row.miou = manifest.evaluation.get("miou") or 0.0
                row.pr = manifest.evaluation.get("pr") or 0.0
                row.sr = manifest.evaluation.get("sr") or 0.0
            rows[f"{manifest.name}/{manifest.version}"] = row
        for key, loaded in list(self._loaded.items()):
            model = loaded.backend.model
            row = rows.setdefault(key, pb.ModelVersion(ref=model_ref(model), backend=loaded.backend.name))
            row.load_s = loaded.load_s
            row.previous = key == self._previous
            if key == ref_of(active):
                row.state = pb.VERSION_STATE_ACTIVE
            elif shadow is not None and key == ref_of(shadow.model):
                row.state = pb.VERSION_STATE_SHADOW
            else:
                row.state = pb.VERSION_STATE_LOADED
        return [rows[key] for key in sorted(rows)]
