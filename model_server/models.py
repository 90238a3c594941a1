"""Model versions on a running server: list, load, activate, roll back, unload and shadow.

``ModelHost.execute(ModelCommand) -> ModelStatus`` is the one entry point; the Zenoh admin queryable
(``model_server/admin.py``), the HTTP admin routes and the CLI all go through it, one operation at a
time. What each operation guarantees:

* **load** verifies every digest of the version's manifest (``model_server/registry.py``) before a
  weight is read, checks on a GPU that the weights it would add fit the free memory
  (``check_free_memory``), loads it beside the active one and warms it up with N synthetic decisions.
  Only then does it count as loaded. qwen-vl versions on the same base checkpoint share one copy of
  it (``model_server/shared_base.py``): a second adapter version adds only its adapter. A load runs
  outside the operations' lock, so status, list, activate and rollback answer while it runs; one
  load at a time. Any failure — a registry or backend error, a shape mismatch, out of memory — is a
  refusal with its reason, and leaves nothing loaded.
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
from pathlib import Path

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
from model_server.metrics import READ_ONLY_MODEL_OPS, model_op_name
from model_server.registry import BASE_PREFIX, Manifest, Registry, RegistryError, backend_options, base_dir, verify
from model_server.shared_base import BasePool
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
        self.generates_tokens = inner.generates_tokens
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


def open_version(
    registry: Registry,
    ref: str,
    device: str | None = None,
    dtype: str | None = None,
    bases: BasePool | None = None,
) -> VersionedBackend:
    """Verify ``ref``'s files and build (not load) its backend: a qwen-vl version is a view on its base
    in ``bases`` (shared with every other version of that base). Raises ``RegistryError``/``BackendError``."""
    manifest = registry.get(ref)
    verify(manifest, registry.root)
    options = backend_options(manifest, registry.root)
    spec = backend_spec(manifest.backend)
    if spec.shares_base and bases is not None:
        adapter = options["adapter_dir"]
        view = bases.view(str(options["model_dir"]), str(adapter) if adapter else None, device, dtype)
        return VersionedBackend(view, manifest)
    options |= {name: value for name, value in {"device": device, "dtype": dtype}.items() if name in spec.options}
    return VersionedBackend(create_backend(manifest.backend, **options), manifest)


# What a load needs beyond the weights (activations, the KV cache of a batch, allocator slack).
LOAD_HEADROOM_BYTES = 2 * 2**30


def check_free_memory(needed_bytes: int, free_bytes: int, what: str, headroom_bytes: int = LOAD_HEADROOM_BYTES) -> None:
    """Refuse (``AdminError``) a load whose weights plus ``headroom_bytes`` do not fit ``free_bytes``."""
    if needed_bytes + headroom_bytes > free_bytes:
        gib = 2**30
        raise AdminError(
            f"not enough free GPU memory to load {what}: its weights need {needed_bytes / gib:.2f} GiB "
            f"+ {headroom_bytes / gib:.2f} GiB headroom, {free_bytes / gib:.2f} GiB is free: "
            "unload a version first"
        )


def weight_bytes(manifest: Manifest, root: Path, bases: BasePool | None) -> int:
    """Bytes of the safetensors the version would add to memory: its adapter's, and its base's unless
    ``bases`` already holds that base."""
    base = base_dir(manifest, root)
    held = (
        bases is not None
        and base is not None
        and any(Path(b.model_dir).resolve() == base.resolve() for b in bases.bases())
    )
    version_dir = Path(root) / manifest.name / manifest.version
    total = 0
    for rel in manifest.files:
        if not rel.endswith(".safetensors"):
            continue
        in_base = rel.startswith(BASE_PREFIX) or (manifest.base is not None and rel.startswith(manifest.base + "/"))
        if in_base and held:
            continue
        path = base / rel.removeprefix(BASE_PREFIX) if rel.startswith(BASE_PREFIX) and base else version_dir / rel
        total += path.stat().st_size
    return total


def free_device_bytes(device: str | None) -> int | None:
    """Free memory of the CUDA device a load would use (None: not a GPU, nothing to check)."""
    import importlib

    try:
        torch = importlib.import_module("torch")
    except ImportError:
        return None
    if not torch.cuda.is_available() or (device is not None and not device.startswith("cuda")):
        return None
    free, _total = torch.cuda.mem_get_info(torch.device(device or "cuda"))
    return int(free)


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
        bases: BasePool | None = None,
    ) -> None:
        self.engine = engine
        self.registry = registry
        self.server_id = server_id
        self.device, self.dtype = device, dtype
        self.warm_up = warm_up
        self.carts = carts
        self.bases = bases if bases is not None else BasePool()
        self._lock = threading.Lock()
        self._loading: str | None = None  # the version a load is reading (one at a time, outside _lock)
        startup = engine.backend
        self._loaded: dict[str, _Loaded] = {ref_of(startup.model): _Loaded(startup, 0.0)}
        self._previous: str | None = None

    # --- the entry point ------------------------------------------------------------------------

    def execute(self, command: pb.ModelCommand) -> pb.ModelStatus:
        op = model_op_name(command.op)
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
        if command.op in READ_ONLY_MODEL_OPS:
            return self._status(ok=True)  # read-only: answers even while a load runs
        try:
            if command.op == pb.MODEL_OP_LOAD:  # long: takes the lock only to check and to publish
                message = handler()
            else:
                with self._lock:
                    message = handler()
            status = self._status(ok=True, message=message)
        except (AdminError, RegistryError, BackendError) as exc:
            status = self._status(ok=False, error=str(exc))
        except Exception as exc:  # a bug or the device (out of memory): still a refusal with its reason
            log.exception("model %s %s failed", op, command.version or "-")
            status = self._status(ok=False, error=f"{op} failed: {type(exc).__name__}: {exc}")
        outcome = status.message if status.ok else f"refused: {status.error}"
        log.info("model %s %s asked by %s: %s", op, command.version or "-", who, outcome)
        self.engine.metrics.model_operations.labels(operation=op, outcome="ok" if status.ok else "refused").inc()
        return status

    # --- what the OpenAI API serves -------------------------------------------------------------

    def loaded(self) -> dict[str, Backend]:
        """Every loaded version by "name/version" (the active one among them)."""
        with self._lock:
            return {key: loaded.backend for key, loaded in self._loaded.items()}

    def resolve(self, model: str) -> Backend | None:
        """The loaded version a request's ``model`` names: "" or the active version's name → the active
        one; "name/version" or a version loaded once; None when nothing loaded answers to it."""
        active = self.engine.backend
        if not model or model == active.model.name or model == ref_of(active.model):
            return active
        loaded = self.loaded()
        if model in loaded:
            return loaded[model]
        matches = [backend for key, backend in loaded.items() if key.split("/", 1)[1] == model]
        return matches[0] if len(matches) == 1 else None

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
        with self._lock:
            if key in self._loaded:
                return f"{key} is already loaded"
            if self._loading is not None:
                raise AdminError(f"a load of {self._loading} is running: one load at a time, ask again when it ends")
            self._loading = key
        try:
            started = time.perf_counter()
            backend = open_version(self.registry, key, self.device, self.dtype, self.bases)
            if (free := free_device_bytes(self.device)) is not None:
                check_free_memory(weight_bytes(manifest, self.registry.root, self.bases), free, key)
            try:
                backend.load()
                backend.warm_up(warm_up)
            except (AdminError, RegistryError, BackendError):
                backend.unload()
                raise
            except Exception as exc:  # RuntimeError: a shape mismatch, torch.cuda.OutOfMemoryError, …
                backend.unload()
                raise AdminError(f"loading {key} failed: {type(exc).__name__}: {exc}") from exc
            load_s = time.perf_counter() - started
            with self._lock:
                self._loaded[key] = _Loaded(backend, load_s)
        finally:
            with self._lock:
                self._loading = None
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
        loading = self._loading
        status = pb.ModelStatus(
            ok=ok,
            error=error,
            message=message or (f"loading {loading}" if loading else ""),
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
