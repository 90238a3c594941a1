"""The HTTP front end (FastAPI), sharing the engine with the Zenoh front end.

Routes:

* ``POST /v1/chat/completions`` — OpenAI-compatible. The last user message carries the frame as an
  ``image_url`` content part (a ``data:image/jpeg;base64,…`` URL, or bare base64) and the stage
  instruction as text; the stage itself is the extra body field ``stage`` (``entry`` / ``lumen`` /
  ``calculus``; with the official client: ``extra_body={"stage": "entry"}``). The answer's message
  content is the decision in the model's output schema; ``bilivla`` in the body repeats it as
  structured fields with the model version and the server's timings. A format failure is a 200 whose
  ``bilivla.status`` is ``format_failure`` and whose content is the raw model text.
  OpenAI's parameters do what they say or are refused: ``model`` picks a loaded version ("", the active
  version's name or "name/version": the active one; another loaded "name/version" or unique version:
  that one; anything else 404); ``n`` (≤ 8) choices, ``temperature``/``top_p``/``seed`` sample among the
  tokens the decision grammar allows (greedy by default, the seed reproducible per choice as
  seed + index); ``max_tokens`` / ``max_completion_tokens`` cut the completion (the forced prefix
  counts) with finish_reason "length"; ``stream`` answers server-sent ``chat.completion.chunk`` events
  as the decoder produces the text (qwen-vl: a piece per decoding step, the scaffold the grammar forces
  arriving with the token before it; the reference detector, which has no tokens, sends its decision as
  one piece), each choice's last chunk carrying ``bilivla``, then ``data: [DONE]``; a failure after the
  first chunk is an ``error`` event; ``response_format`` ``text`` or ``json_object`` (a decision is a
  JSON object). Any other parameter with a value is a 400 naming it, as is sampling or ``max_tokens``
  on a backend that generates no tokens (the reference detector).
* ``GET /v1/models`` (every loaded version, id "name/version"), ``GET /v1/models/{id}`` (404 if not
  loaded), ``GET /health`` (liveness), ``GET /ready`` (200 once the model is loaded and warmed up, 503
  "loading" before), ``GET /metrics``.

Every error is OpenAI's shape, ``{"error": {"message": …, "type": …}}``, declared in the OpenAPI schema
for each status: bad input is a 4xx that says what is wrong (400 bad image or message, 413 too large,
415 not JSON, 422 fails the request schema); an expired deadline is 504, an overloaded or stopping
engine 503. Remote images (``http://…`` URLs) are refused: the server never fetches anything.

Limits, checked before anything reaches the engine, so no request can occupy its worker for long:

* the request body is at most ``MAX_BODY_BYTES`` (8 MiB), else 413 before it is buffered;
* the image passes ``model_server.frame_check.check_frame``, the check the Zenoh front end runs too:
  at most the server's ``max_frame_bytes`` (4 MiB) and ``max_frame_pixels`` (4096×4096, read from the
  frame header without decoding: a bomb of a few hundred bytes declaring 20000×20000 is 413), a JPEG
  by its magic bytes (PNG and other formats are 400) and whole (a frame cut off in transit is 400);
* ``timeout_s`` is at least ``MIN_TIMEOUT_S`` (0.1 s: no inference plus round trip fits in less) and at
  most 60 s, else 422.

A JPEG that passes these checks but that the backend cannot use (1×1, say) is a 200 format failure, as
the backend reports it.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import json
import time
import uuid
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, StreamingResponse
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from model_server.backends.base import CUT_AT_MAX_TOKENS, Backend, Sampling
from model_server.decision_schema import format_decision
from model_server.engine import Engine, RequestOptions
from model_server.frame_check import FrameLimits, FrameRefused, check_frame
from model_server.models import ModelHost, ref_of
from protos import pb
from services.codec import encode_jpeg
from services.domain import Action, Stage, Target
from services.wire import PB_TO_ACTION, PB_TO_TARGET, STAGE_TO_PB, box_from_pb

MAX_BODY_BYTES = 8 * 1024 * 1024
MIN_TIMEOUT_S = 0.1
MAX_CHOICES = 8
MAX_COMPLETION_TOKENS = 4096
# OpenAI parameters this server does not implement: accepted only without a value (null, false, 0, [], {}).
_NOT_ASKED: tuple[object, ...] = (None, False, 0, [], {})
# A validation error lists at most this many problems (a 10 000-item body would list 10 000).
_MAX_PROBLEMS = 5


class ImageURL(BaseModel):
    url: str = Field(max_length=8 * 1024 * 1024)


class ContentPart(BaseModel):
    type: Literal["text", "image_url"]
    text: str | None = Field(default=None, max_length=4096)
    image_url: ImageURL | None = None


class ChatMessage(BaseModel):
    role: Literal["system", "user", "assistant"]
    # The bounds differ by form: a plain string is text, a list holds at most 16 parts.
    content: Annotated[str, Field(max_length=4096)] | Annotated[list[ContentPart], Field(max_length=16)]


# The request the schema shows (and its fuzzers start from): a 32×32 grey frame at the entry stage.
_EXAMPLE_REQUEST: dict[str, Any] = {
    "model": "reference-detector",
    "messages": [
        {
            "role": "user",
            "content": [
                {"type": "text", "text": Stage.ENTRY_NAVIGATION.instruction},
                {
                    "type": "image_url",
                    "image_url": {
                        "url": "data:image/jpeg;base64,"
                        + base64.b64encode(encode_jpeg(np.full((32, 32, 3), 128, np.uint8))).decode()
                    },
                },
            ],
        }
    ],
    "stage": "entry",
    "timeout_s": 5.0,
}


class ChatCompletionRequest(BaseModel):
    # extra: OpenAI clients send fields we do not use
    model_config = ConfigDict(extra="allow", json_schema_extra={"examples": [_EXAMPLE_REQUEST]})

    model: str = Field(default="", max_length=256)
    messages: list[ChatMessage] = Field(min_length=1, max_length=32)
    stage: Literal["entry", "lumen", "calculus"]
    # Seconds the caller will wait; past it the request is answered 504 without model time. Below
    # MIN_TIMEOUT_S no inference plus HTTP round trip fits: a 422 that says so, not a certain 504.
    timeout_s: float = Field(default=5.0, ge=MIN_TIMEOUT_S, le=60, allow_inf_nan=False)
    stream: bool = False
    stream_options: dict[str, bool] | None = Field(default=None, description='{"include_usage": true}')
    n: int = Field(default=1, ge=1, le=MAX_CHOICES)
    temperature: float | None = Field(default=None, ge=0, le=2, allow_inf_nan=False)
    top_p: float | None = Field(default=None, gt=0, le=1, allow_inf_nan=False)
    seed: int | None = Field(default=None, ge=0, le=2**63 - 1)
    max_tokens: int | None = Field(default=None, ge=1, le=MAX_COMPLETION_TOKENS)
    max_completion_tokens: int | None = Field(default=None, ge=1, le=MAX_COMPLETION_TOKENS)
    user: str | None = Field(default=None, max_length=256)
    response_format: dict[str, Any] | None = Field(default=None, description='{"type": "text" | "json_object"}')


class ErrorInfo(BaseModel):
    message: str = Field(min_length=1, description="What is wrong, for the operator to read")
    type: Literal["invalid_request_error", "server_error"]


class ErrorResponse(BaseModel):
    """Every 4xx and 5xx answer, in OpenAI's error shape."""

    error: ErrorInfo


class AssistantMessage(BaseModel):
    role: Literal["assistant"]
    content: str = Field(description="The decision in the model's output schema, or the raw model text")


class Choice(BaseModel):
    index: int
    message: AssistantMessage
    finish_reason: Literal["stop", "length"]


class Usage(BaseModel):
    prompt_tokens: int
    completion_tokens: int
    total_tokens: int


class ModelRef(BaseModel):
    name: str
    version: str
    digest: str


class ServerTimings(BaseModel):
    queue_s: float
    preprocess_s: float
    inference_s: float
    prefill_s: float
    decode_s: float
    total_s: float
    batch_size: int
    forward_passes: int


class DecisionFields(BaseModel):
    """The decision as structured fields (``ok``), or why the model's output did not parse."""

    status: Literal["ok", "format_failure"]
    model: ModelRef
    timings: ServerTimings
    target: Target | None = None
    bbox: list[float] | None = Field(default=None, min_length=4, max_length=4, description="x, y, w, h in 0–1")
    action: Action | None = None
    error: str | None = None


class ChatCompletion(BaseModel):
    id: str
    object: Literal["chat.completion"]
    created: int
    model: str
    choices: list[Choice] = Field(min_length=1, max_length=MAX_CHOICES)
    usage: Usage
    bilivla: DecisionFields = Field(description="The first choice as structured fields")


class Health(BaseModel):
    status: Literal["ok"]


class Readiness(BaseModel):
    status: Literal["ready", "loading"]
    model: str
    version: str


class ModelCard(BaseModel):
    id: str
    object: Literal["model"]
    created: int
    owned_by: str
    version: str
    digest: str


class ModelList(BaseModel):
    object: Literal["list"]
    data: list[ModelCard]


def _documented_error(description: str) -> dict[str, Any]:
    return {"model": ErrorResponse, "description": description}


def _error_body(message: str, status: int) -> dict[str, Any]:
    return {"error": {"message": message, "type": "invalid_request_error" if status < 500 else "server_error"}}


CHAT_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "model": ChatCompletion,
        "description": "A decision, or a format failure (``bilivla.status``); with ``stream``, server-sent chunks",
        "content": {"text/event-stream": {"schema": {"type": "string"}}},
    },
    400: _documented_error(
        "The image or the messages are unusable (not a whole JPEG, no user message, …), or a parameter this "
        "server or the chosen version does not support"
    ),
    404: _documented_error("``model`` names no version loaded on this server"),
    413: _documented_error("The body, the image or its declared pixel count is over the server's limit"),
    415: _documented_error("The body is not JSON"),
    422: _documented_error("The body does not match the request schema"),
    503: _documented_error("The engine is overloaded or stopping"),
    504: _documented_error("No decision within the request's ``timeout_s``"),
}


class _BodyTooLarge(Exception):
    """Raised from ``receive`` when a streamed body passes ``MAX_BODY_BYTES``."""


def _too_large_message(limit: int) -> str:
    return f"the request body is larger than {limit} bytes: send one JPEG frame"


class _BodyLimit:
    """ASGI middleware: a body over ``max_bytes`` is refused (413) before it is buffered.

    A declared ``Content-Length`` is answered at once; a chunked body is counted as it arrives and
    stops the read at the limit (``_BodyTooLarge``, turned into the 413 by the error handler)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length", b"")
        if declared.isdigit() and int(declared) > self.max_bytes:
            response = JSONResponse(_error_body(_too_large_message(self.max_bytes), 413), status_code=413)
            await response(scope, receive, send)
            return
        received = 0

        async def counted() -> Message:
            nonlocal received
            message = await receive()
            received += len(message.get("body", b""))
            if received > self.max_bytes:
                raise _BodyTooLarge(_too_large_message(self.max_bytes))
            return message

        await self.app(scope, counted, send)


def _decode_image(url: str, limits: FrameLimits) -> bytes:
    if url.startswith(("http://", "https://")):
        raise HTTPException(400, "remote image URLs are not fetched: send the frame as a base64 data URL")
    if url.startswith("data:"):
        _, comma, data = url.partition(",")
        if not comma:
            raise HTTPException(400, "the data URL has no ',': send data:image/jpeg;base64,<the JPEG in base64>")
    else:
        data = url
    try:
        raw = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise HTTPException(400, "the image is not valid base64") from exc
    try:  # the same check as every other front end's (model_server.frame_check)
        check_frame(raw, limits)
    except FrameRefused as exc:
        raise HTTPException(413 if exc.too_large else 400, str(exc)) from exc
    return raw


def _observation(body: ChatCompletionRequest, limits: FrameLimits) -> pb.Observation:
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
        jpeg=_decode_image(images[0], limits),
        deadline_s=body.timeout_s,
    )


def _finish_reason(decision: pb.Decision) -> str:
    return "length" if decision.error.startswith(CUT_AT_MAX_TOKENS) else "stop"


def _completion(decisions: Sequence[pb.Decision], model_name: str) -> dict[str, Any]:
    first = _completion_one(decisions[0], model_name)
    choices = [_completion_one(d, model_name)["choices"][0] | {"index": i} for i, d in enumerate(decisions)]
    usage = {
        "prompt_tokens": sum(d.timings.prompt_tokens for d in decisions),
        "completion_tokens": sum(d.timings.generated_tokens for d in decisions),
    }
    usage["total_tokens"] = usage["prompt_tokens"] + usage["completion_tokens"]
    return first | {"choices": choices, "usage": usage}


def _completion_one(decision: pb.Decision, model_name: str) -> dict[str, Any]:
    structured: dict[str, Any] = {
        "status": pb.DecisionStatus.Name(decision.status).removeprefix("DECISION_").lower(),
        "model": {"name": decision.model.name, "version": decision.model.version, "digest": decision.model.digest},
        "timings": {
            name: getattr(decision.timings, name)
            for name in (
                "queue_s",
                "preprocess_s",
                "inference_s",
                "prefill_s",
                "decode_s",
                "total_s",
                "batch_size",
                "forward_passes",
            )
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
        "choices": [
            {
                "index": 0,
                "message": {"role": "assistant", "content": content},
                "finish_reason": _finish_reason(decision),
            }
        ],
        "usage": {
            "prompt_tokens": decision.timings.prompt_tokens,
            "completion_tokens": decision.timings.generated_tokens,
            "total_tokens": decision.timings.prompt_tokens + decision.timings.generated_tokens,
        },
        "bilivla": structured,
    }


def _is_json(content_type: str) -> bool:
    media = content_type.partition(";")[0].strip().lower()
    return media == "application/json" or (media.startswith("application/") and media.endswith("+json"))


def _validation_message(errors: Sequence[Any]) -> str:
    """pydantic's errors as one line an operator can act on (the first few of them)."""
    problems = []
    for error in errors[:_MAX_PROBLEMS]:
        if error["type"] == "json_invalid":
            reason = error.get("ctx", {}).get("error", error["msg"])
            problems.append(f"the body is not valid JSON: {reason} at character {error['loc'][-1]}")
        elif tuple(error["loc"]) == ("body",) and error["type"] == "missing":
            problems.append("the request has no body: send the chat completion request as JSON")
        else:
            problems.append(f"{'.'.join(str(p) for p in error['loc'])}: {error['msg']}")
    more = len(errors) - _MAX_PROBLEMS
    return "; ".join(problems) + (f" (and {more} more problems)" if more > 0 else "")


def _http_error(exc: StarletteHTTPException) -> tuple[int, str]:
    """Status and message of an HTTP exception; FastAPI's "error parsing the body" is told by its cause."""
    cause = exc.__cause__
    if isinstance(cause, _BodyTooLarge):
        return 413, str(cause)
    if isinstance(cause, UnicodeDecodeError):
        return 400, "the body is not UTF-8: send the request as UTF-8 JSON"
    if isinstance(cause, RecursionError):
        return 400, "the body's JSON nests too deeply to parse"
    return exc.status_code, str(exc.detail) or "bad request"


@dataclass(frozen=True, slots=True)
class _Event:
    """What the engine sent for choice ``index``: a piece of its text, or its decision (the last event)."""

    index: int
    text: str = ""
    decision: pb.Decision | None = None


class _Events:
    """The engine's callbacks (its thread) for one request, delivered in order on the event loop."""

    def __init__(self, loop: asyncio.AbstractEventLoop, timeout_s: float) -> None:
        self._loop = loop
        self._queue: asyncio.Queue[_Event] = asyncio.Queue()
        self._deadline = loop.time() + timeout_s

    def _put(self, event: _Event) -> None:
        self._loop.call_soon_threadsafe(self._queue.put_nowait, event)

    def text_sink(self, index: int) -> Callable[[str], None]:
        return lambda text: self._put(_Event(index, text=text))

    def decision_sink(self, index: int) -> Callable[[pb.Decision], None]:
        return lambda decision: self._put(_Event(index, decision=decision))

    async def next(self) -> _Event:
        """The next event; ``HTTPException`` 504 once the request's time is up."""
        try:
            return await asyncio.wait_for(self._queue.get(), max(0.0, self._deadline - self._loop.time()))
        except TimeoutError as exc:
            raise HTTPException(504, "no decision within the request's timeout") from exc


def _check_decision(decision: pb.Decision) -> None:
    """Raise the HTTP error of a decision that is not an answer (expired, refused, the backend failed)."""
    if decision.status == pb.DECISION_DEADLINE_EXCEEDED:
        raise HTTPException(504, decision.error or "deadline passed before inference")
    if decision.status == pb.DECISION_BAD_REQUEST:
        raise HTTPException(400, decision.error)
    if decision.status == pb.DECISION_SERVER_ERROR:
        raise HTTPException(503, decision.error)


def _sse(event: dict[str, Any]) -> str:
    return f"data: {json.dumps(event)}\n\n"


async def _stream(events: _Events, first: _Event, n: int, model_name: str, include_usage: bool) -> AsyncIterator[str]:
    """OpenAI's server-sent chunks, as the engine produces them: each choice's role, its text piece by piece
    while it is decoded (a backend without tokens: the whole text with its decision), its finish (with the
    decision's ``bilivla`` fields), the usage if asked, then ``[DONE]``. A failure after the first chunk is
    an ``error`` event (the official client raises it), and the stream ends there."""
    head = {"id": f"chatcmpl-{uuid.uuid4().hex}", "object": "chat.completion.chunk", "created": int(time.time())}
    head["model"] = model_name

    def chunk(index: int, delta: dict[str, Any], finish: str | None = None, **extra: Any) -> str:
        return _sse(head | {"choices": [{"index": index, "delta": delta, "finish_reason": finish}]} | extra)

    for index in range(n):
        yield chunk(index, {"role": "assistant", "content": ""})
    sent = [""] * n
    decisions: dict[int, pb.Decision] = {}
    event = first
    while True:
        if event.decision is None:
            sent[event.index] += event.text
            yield chunk(event.index, {"content": event.text})
        else:
            try:
                _check_decision(event.decision)
            except HTTPException as exc:
                yield _sse(_error_body(str(exc.detail), exc.status_code))
                return
            decisions[event.index] = event.decision
            answer = _completion_one(event.decision, model_name)
            content, streamed = answer["choices"][0]["message"]["content"], sent[event.index]
            if not content.startswith(streamed):  # by construction never: the pieces are the decoded text
                yield _sse(_error_body("the streamed text is not the decision's: discard it", 500))
                return
            if len(content) > len(streamed):
                yield chunk(event.index, {"content": content[len(streamed) :]})
            finish = answer["choices"][0]["finish_reason"]
            yield chunk(event.index, {}, finish, bilivla=answer["bilivla"])
            if len(decisions) == n:
                break
        try:
            event = await events.next()
        except HTTPException as exc:
            yield _sse(_error_body(str(exc.detail), exc.status_code))
            return
    if include_usage:
        usage = _completion([decisions[i] for i in range(n)], model_name)["usage"]
        yield _sse(head | {"choices": [], "usage": usage})
    yield "data: [DONE]\n\n"


def _unsupported(body: ChatCompletionRequest, backend: Backend) -> str | None:
    """Why the request asks for something not served (the parameter named), or None."""
    for name, value in (body.model_extra or {}).items():
        if not any(value is v or (type(value) is type(v) and value == v) for v in _NOT_ASKED):
            return f"unsupported parameter {name!r}: this server answers each request with decisions only"
    if body.response_format is not None and body.response_format.get("type") not in ("text", "json_object"):
        return "unsupported parameter 'response_format': only type text or json_object (a decision is a JSON object)"
    if body.stream_options is not None and set(body.stream_options) - {"include_usage"}:
        return "unsupported parameter 'stream_options': only include_usage"
    if not backend.generates_tokens:
        what = f"the {backend.name} backend ({ref_of(backend.model)}) generates no tokens"
        if body.temperature:
            return f"unsupported parameter 'temperature': {what}, it is deterministic"
        for name in ("top_p", "seed", "max_tokens", "max_completion_tokens"):
            if getattr(body, name) is not None:
                return f"unsupported parameter {name!r}: {what}"
    return None


def create_app(
    engine: Engine, registry: CollectorRegistry, ready: bool = True, host: ModelHost | None = None
) -> FastAPI:
    app = FastAPI(title="BiliVLA model server", version="1", description=__doc__)
    app.state.ready = ready
    app.add_middleware(_BodyLimit, max_bytes=MAX_BODY_BYTES)

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        content_type = request.headers.get("content-type", "")
        if any(tuple(e["loc"][:1]) == ("body",) for e in errors) and not _is_json(content_type):
            message = (
                f"send the body as JSON with content-type application/json (got {content_type or 'no content-type'})"
            )
            return JSONResponse(_error_body(message, 415), status_code=415)
        return JSONResponse(_error_body(_validation_message(errors), 422), status_code=422)

    # Starlette's class, so routing's 404 / 405 and FastAPI's body-parsing 400 get the same shape as ours.
    @app.exception_handler(StarletteHTTPException)
    async def http_error(_request: Request, exc: StarletteHTTPException) -> JSONResponse:
        status, message = _http_error(exc)
        return JSONResponse(_error_body(message, status), status_code=status, headers=exc.headers)

    @app.exception_handler(Exception)
    async def internal_error(_request: Request, exc: Exception) -> JSONResponse:
        # A bug, still in the documented shape; Starlette re-raises it afterwards, so the log has the traceback.
        message = f"internal server error ({type(exc).__name__}): the server log has the traceback"
        return JSONResponse(_error_body(message, 500), status_code=500)

    @app.get("/health")
    async def health() -> Health:
        return Health(status="ok")

    @app.get("/ready", responses={200: {"model": Readiness}, 503: {"model": Readiness, "description": "Loading"}})
    async def is_ready() -> JSONResponse:
        model = engine.backend.model
        body = {"status": "ready" if app.state.ready else "loading", "model": model.name, "version": model.version}
        return JSONResponse(body, status_code=200 if app.state.ready else 503)

    @app.get("/metrics", response_class=PlainTextResponse)
    async def metrics() -> PlainTextResponse:
        return PlainTextResponse(generate_latest(registry).decode(), media_type=CONTENT_TYPE_LATEST)

    def loaded() -> dict[str, Backend]:
        if host is not None:
            return host.loaded()
        return {ref_of(engine.backend.model): engine.backend}

    def card(key: str, backend: Backend) -> ModelCard:
        model = backend.model
        return ModelCard(
            id=key, object="model", created=0, owned_by="bilivla", version=model.version, digest=model.digest
        )

    def resolve(model: str) -> Backend:
        found = host.resolve(model) if host is not None else None
        if host is None and (not model or model in (engine.backend.model.name, ref_of(engine.backend.model))):
            found = engine.backend
        if found is None:
            known = ", ".join(sorted(loaded()))
            raise HTTPException(404, f"model {model!r} is not loaded on this server (loaded: {known})")
        return found

    @app.get("/v1/models")
    async def models() -> ModelList:
        return ModelList(object="list", data=[card(k, b) for k, b in sorted(loaded().items())])

    @app.get("/v1/models/{model_id:path}", responses={404: _documented_error("Not a loaded version")})
    async def model(model_id: str) -> ModelCard:
        found = loaded().get(model_id)
        if found is None:
            raise HTTPException(404, f"model {model_id!r} is not loaded on this server (loaded: {', '.join(loaded())})")
        return card(model_id, found)

    @app.post("/v1/chat/completions", response_model=None, responses=CHAT_RESPONSES)
    async def chat_completions(body: ChatCompletionRequest) -> Any:
        backend = resolve(body.model)
        if (reason := _unsupported(body, backend)) is not None:
            raise HTTPException(400, reason)
        try:
            observation = _observation(body, engine.frame_limits)
        except ValueError as exc:  # Stage.parse
            raise HTTPException(400, str(exc)) from exc
        events = _Events(asyncio.get_running_loop(), body.timeout_s + 1.0)
        limit = body.max_completion_tokens or body.max_tokens
        chosen = None if backend is engine.backend else backend
        for index in range(body.n):
            seed = body.seed + index if body.seed is not None else None
            sampling = Sampling(temperature=body.temperature or 0.0, top_p=body.top_p or 1.0, seed=seed)
            choice = pb.Observation()
            choice.CopyFrom(observation)
            choice.cart_id = f"{observation.cart_id}-{index}"  # each choice its own request: none supersedes another
            on_text = events.text_sink(index) if body.stream else None
            engine.submit(choice, events.decision_sink(index), RequestOptions(chosen, sampling, limit, on_text))
        model_name = ref_of(backend.model) if body.model else backend.model.name
        if body.stream:
            # The status is decided by the first event: a refusal before any text is still an HTTP error.
            first = await events.next()
            if first.decision is not None:
                _check_decision(first.decision)
            include_usage = bool((body.stream_options or {}).get("include_usage"))
            chunks = _stream(events, first, body.n, model_name, include_usage)
            return StreamingResponse(chunks, media_type="text/event-stream")
        decisions: dict[int, pb.Decision] = {}
        while len(decisions) < body.n:
            event = await events.next()
            if event.decision is not None:
                decisions[event.index] = event.decision
        for decision in decisions.values():
            _check_decision(decision)
        return _completion([decisions[i] for i in range(body.n)], model_name)

    return app
