"""The HTTP front end (FastAPI), sharing the engine with the Zenoh front end.

Routes:

* ``POST /v1/chat/completions`` — OpenAI-compatible. The last user message carries the frame as an
  ``image_url`` content part (a ``data:image/jpeg;base64,…`` URL, or bare base64) and the stage
  instruction as text; the stage itself is the extra body field ``stage`` (``entry`` / ``lumen`` /
  ``calculus``; with the official client: ``extra_body={"stage": "entry"}``). The answer's message
  content is the decision in the model's output schema; ``bilivla`` in the body repeats it as
  structured fields with the model version and the server's timings. A format failure is a 200 whose
  ``bilivla.status`` is ``format_failure`` and whose content is the raw model text.
* ``GET /v1/models``, ``GET /health`` (liveness), ``GET /ready`` (model loaded), ``GET /metrics``.

Bad input is a 4xx that says what is wrong; an expired deadline is 504, an overloaded or stopping
engine 503. Remote images (``http://…`` URLs) are refused: the server never fetches anything.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import time
import uuid
from typing import Any, Literal

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from pydantic import BaseModel, ConfigDict, Field

from model_server.decision_schema import format_decision
from model_server.engine import Engine
from protos import pb
from services.domain import Stage
from services.wire import PB_TO_ACTION, PB_TO_TARGET, STAGE_TO_PB, box_from_pb

MAX_IMAGE_BYTES = 4 * 1024 * 1024


class ImageURL(BaseModel):
    url: str = Field(max_length=8 * 1024 * 1024)


class ContentPart(BaseModel):
    type: Literal["text", "image_url"]
    text: str | None = Field(default=None, max_length=4096)
    image_url: ImageURL | None = None


class ChatMessage(BaseModel):
    role: Literal["system", "user", "assistant"]
    content: str | list[ContentPart] = Field(max_length=16)


class ChatCompletionRequest(BaseModel):
    model_config = ConfigDict(extra="allow")  # OpenAI clients send fields we do not use

    model: str = Field(default="", max_length=256)
    messages: list[ChatMessage] = Field(min_length=1, max_length=32)
    stage: Literal["entry", "lumen", "calculus"]
    # Seconds the caller will wait; past it the request is answered 504 without model time.
    timeout_s: float = Field(default=5.0, gt=0, le=60)


def _decode_image(url: str) -> bytes:
    if url.startswith(("http://", "https://")):
        raise HTTPException(400, "remote image URLs are not fetched: send the frame as a base64 data URL")
    data = url.split(",", 1)[1] if url.startswith("data:") else url
    try:
        raw = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise HTTPException(400, "the image is not valid base64") from exc
    if not raw:
        raise HTTPException(400, "the image is empty")
    if len(raw) > MAX_IMAGE_BYTES:
        raise HTTPException(413, f"the image is larger than {MAX_IMAGE_BYTES} bytes")
    return raw


def _observation(body: ChatCompletionRequest) -> pb.Observation:
    user = [m for m in body.messages if m.role == "user"]
    if not user:
        raise HTTPException(400, "no user message: send the frame and the instruction as the user's message")
    content = user[-1].content
    parts = [ContentPart(type="text", text=content)] if isinstance(content, str) else content
    images = [p.image_url.url for p in parts if p.type == "image_url" and p.image_url is not None]
    if len(images) != 1:
        raise HTTPException(400, f"the user message needs exactly one image_url part, found {len(images)}")
    instruction = " ".join(p.text for p in parts if p.type == "text" and p.text)
    return pb.Observation(
        cart_id=f"http-{uuid.uuid4().hex[:12]}",  # every HTTP request stands alone: nothing supersedes it
        stage=STAGE_TO_PB[Stage.parse(body.stage)],
        instruction=instruction or Stage.parse(body.stage).instruction,
        jpeg=_decode_image(images[0]),
        deadline_s=body.timeout_s,
    )


def _completion(decision: pb.Decision, model_name: str) -> dict[str, Any]:
    structured: dict[str, Any] = {
        "status": pb.DecisionStatus.Name(decision.status).removeprefix("DECISION_").lower(),
        "model": {"name": decision.model.name, "version": decision.model.version, "digest": decision.model.digest},
        "timings": {
            "queue_s": decision.timings.queue_s,
            "preprocess_s": decision.timings.preprocess_s,
            "inference_s": decision.timings.inference_s,
            "total_s": decision.timings.total_s,
            "batch_size": decision.timings.batch_size,
        },
    }
    if decision.status == pb.DECISION_OK:
        target, action, box = PB_TO_TARGET[decision.target], PB_TO_ACTION[decision.action], box_from_pb(decision.bbox)
        content = format_decision(target, box, action)
        structured |= {"target": target.value, "bbox": [box.x, box.y, box.w, box.h], "action": action.value}
    else:
        content = decision.raw_output
        structured["error"] = decision.error
    return {
        "id": f"chatcmpl-{uuid.uuid4().hex}",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": model_name,
        "choices": [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}],
        "usage": {"prompt_tokens": 0, "completion_tokens": 0, "total_tokens": 0},
        "bilivla": structured,
    }


def create_app(engine: Engine, registry: CollectorRegistry, ready: bool = True) -> FastAPI:
    app = FastAPI(title="BiliVLA model server", version="1", description=__doc__)
    app.state.ready = ready

    @app.exception_handler(RequestValidationError)
    async def invalid_request(_request: Request, exc: RequestValidationError) -> JSONResponse:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())
        return JSONResponse({"error": {"message": problems, "type": "invalid_request_error"}}, status_code=422)

    @app.exception_handler(HTTPException)
    async def http_error(_request: Request, exc: HTTPException) -> JSONResponse:
        kind = "invalid_request_error" if exc.status_code < 500 else "server_error"
        return JSONResponse({"error": {"message": exc.detail, "type": kind}}, status_code=exc.status_code)

    @app.get("/health")
    async def health() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/ready")
    async def is_ready() -> JSONResponse:
        model = engine.backend.model
        body = {"status": "ready" if app.state.ready else "loading", "model": model.name, "version": model.version}
        return JSONResponse(body, status_code=200 if app.state.ready else 503)

    @app.get("/metrics")
    async def metrics() -> PlainTextResponse:
        return PlainTextResponse(generate_latest(registry).decode(), media_type=CONTENT_TYPE_LATEST)

    @app.get("/v1/models")
    async def models() -> dict[str, Any]:
        model = engine.backend.model
        entry = {
            "id": model.name,
            "object": "model",
            "created": 0,
            "owned_by": "bilivla",
            "version": model.version,
            "digest": model.digest,
        }
        return {"object": "list", "data": [entry]}

    @app.post("/v1/chat/completions")
    async def chat_completions(body: ChatCompletionRequest) -> dict[str, Any]:
        try:
            observation = _observation(body)
        except ValueError as exc:  # Stage.parse
            raise HTTPException(400, str(exc)) from exc
        loop = asyncio.get_running_loop()
        answer: asyncio.Future[pb.Decision] = loop.create_future()

        def settle(decision: pb.Decision) -> None:
            if not answer.done():  # the caller may have given up already
                answer.set_result(decision)

        def reply(decision: pb.Decision) -> None:
            loop.call_soon_threadsafe(settle, decision)

        engine.submit(observation, reply)
        try:
            decision = await asyncio.wait_for(answer, body.timeout_s + 1.0)
        except TimeoutError as exc:
            raise HTTPException(504, "no decision within the request's timeout") from exc
        if decision.status == pb.DECISION_DEADLINE_EXCEEDED:
            raise HTTPException(504, decision.error or "deadline passed before inference")
        if decision.status == pb.DECISION_SERVER_ERROR:
            code = 400 if "JPEG" in decision.error or "image" in decision.error else 503
            raise HTTPException(code, decision.error)
        return _completion(decision, engine.backend.model.name)

    return app
