"""The HTTP admin routes: the model-version operations of ``ModelHost`` behind a bearer token.

* ``GET /admin/models`` (list), ``GET /admin/status``;
* ``POST /admin/models/{load,activate,rollback,unload,shadow}`` with a JSON body
  (``{"version": "bilivla/1.2", "force": false, "warm_up": 0, "stop": false}``, fields as needed);
* vLLM's ``POST /v1/load_lora_adapter`` (``{"lora_name": "bilivla/1.2", "lora_path": …}``) and
  ``POST /v1/unload_lora_adapter`` (``{"lora_name": …}``), mapped onto the registry: ``lora_name``
  is a packed version, and ``lora_path``, if given, must be that version's folder (an adapter is
  packed with ``bilivla model pack`` before it can be served, so its digests are known).

Every route needs ``Authorization: Bearer <token>``: none is 401, a wrong one 403, and a server
started without a token answers 503 (the admin API is never open). A refused operation is 409 with
the reason; nothing changed. The answer is the ``ModelStatus`` as JSON.
"""

# No "from __future__ import annotations": FastAPI must evaluate the Depends() of local functions at def time.

import logging
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from google.protobuf.json_format import MessageToDict
from pydantic import BaseModel, ConfigDict, Field

from model_server.models import ModelHost
from protos import pb

log = logging.getLogger(__name__)


class VersionBody(BaseModel):
    model_config = ConfigDict(extra="forbid")

    version: str = Field(default="", max_length=256)
    force: bool = False
    warm_up: int = Field(default=0, ge=0, le=1000)
    stop: bool = False


class LoadLoraBody(BaseModel):
    lora_name: str = Field(min_length=1, max_length=256)
    lora_path: str | None = Field(default=None, max_length=4096)


class UnloadLoraBody(BaseModel):
    lora_name: str = Field(min_length=1, max_length=256)
    lora_int_id: int | None = None  # vLLM clients send it; the name is what counts here


_OPS = {
    "load": pb.MODEL_OP_LOAD,
    "activate": pb.MODEL_OP_ACTIVATE,
    "rollback": pb.MODEL_OP_ROLLBACK,
    "unload": pb.MODEL_OP_UNLOAD,
    "shadow": pb.MODEL_OP_SHADOW,
}


def status_json(status: pb.ModelStatus) -> dict[str, Any]:
    return MessageToDict(status, preserving_proto_field_name=True, always_print_fields_with_no_presence=True)


def add_admin_routes(
    app: FastAPI, host: ModelHost, token: str, on_failure: Callable[[str], None] | None = None
) -> None:
    """``on_failure(reason)`` ("missing", "wrong") is called for every refused token (the server counts)."""
    bearer = HTTPBearer(auto_error=False)

    def refuse(request: Request, reason: str) -> None:
        if on_failure is not None:
            on_failure(reason)
        client = request.client.host if request.client is not None else "unknown"
        log.warning("refused admin %s %s from %s: %s token", request.method, request.url.path, client, reason)

    def admin(
        request: Request,
        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
    ) -> str:
        if not token:
            raise HTTPException(503, "the admin API is disabled: start the server with admin_token set")
        if credentials is None or credentials.scheme.lower() != "bearer":
            refuse(request, "missing")
            raise HTTPException(
                401, "admin routes need 'Authorization: Bearer <token>'", {"WWW-Authenticate": "Bearer"}
            )
        if not secrets.compare_digest(credentials.credentials.encode(), token.encode()):
            refuse(request, "wrong")
            raise HTTPException(403, "wrong admin token")
        client = request.client.host if request.client is not None else "unknown"
        return f"http:{client}"

    async def run(command: pb.ModelCommand) -> dict[str, Any]:
        status = await run_in_threadpool(host.execute, command)  # a load may take minutes
        if not status.ok:
            raise HTTPException(409, status.error)
        return status_json(status)

    @app.get("/admin/models")
    async def list_models(who: Annotated[str, Depends(admin)]) -> dict[str, Any]:
        return await run(pb.ModelCommand(op=pb.MODEL_OP_LIST, requested_by=who))

    @app.get("/admin/status")
    async def status(who: Annotated[str, Depends(admin)]) -> dict[str, Any]:
        return await run(pb.ModelCommand(op=pb.MODEL_OP_STATUS, requested_by=who))

    @app.post("/admin/models/{operation}")
    async def operate(operation: str, body: VersionBody, who: Annotated[str, Depends(admin)]) -> dict[str, Any]:
        op = _OPS.get(operation)
        if op is None:
            raise HTTPException(404, f"unknown model operation {operation!r} (known: {', '.join(_OPS)})")
        command = pb.ModelCommand(
            op=op, version=body.version, force=body.force, warm_up=body.warm_up, stop=body.stop, requested_by=who
        )
        return await run(command)

    @app.post("/v1/load_lora_adapter")
    async def load_lora_adapter(body: LoadLoraBody, who: Annotated[str, Depends(admin)]) -> dict[str, Any]:
        if body.lora_path is not None:
            registry = host.registry
            if registry is None:
                raise HTTPException(409, "this server has no model registry (set registry = DIR in its config)")
            try:
                packed = registry.path(registry.get(body.lora_name)).resolve()
            except ValueError as exc:  # RegistryError: unknown version
                raise HTTPException(404, str(exc)) from exc
            if Path(body.lora_path).resolve() not in (packed, packed / "adapter"):
                raise HTTPException(
                    400,
                    f"lora_path {body.lora_path!r} is not the packed folder of {body.lora_name!r} ({packed}): "
                    "pack the adapter with 'bilivla model pack' and load it by name",
                )
        return await run(pb.ModelCommand(op=pb.MODEL_OP_LOAD, version=body.lora_name, requested_by=who))

    @app.post("/v1/unload_lora_adapter")
    async def unload_lora_adapter(body: UnloadLoraBody, who: Annotated[str, Depends(admin)]) -> dict[str, Any]:
        return await run(pb.ModelCommand(op=pb.MODEL_OP_UNLOAD, version=body.lora_name, requested_by=who))
