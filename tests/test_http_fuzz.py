"""The HTTP API fuzzed from its own OpenAPI schema (schemathesis) on a real uvicorn, plus hostile bodies.

The requirement: bad input gets a 4xx with a clear message, never a 500 or a hung worker. Schemathesis
generates requests from the schema (valid ones, schema-violating ones, and its coverage probes:
boundary values, undeclared methods and content types) and sends each over TCP to the live server;
every response must be documented (status, content type, body schema), never a 5xx, and every 4xx
must carry ``{"error": {"message": <non-empty>, "type": …}}``. The only real JPEG schemathesis sends
is the one in the schema's example request, so the hostile images (bomb, truncated, PNG, 1×1) and
bodies (nesting, size, encoding) are written by hand below. The last test proves that after all of
it the engine's worker still answers a real frame at once.

The schema is the app's own (``app.openapi()``, the document the server serves at ``/openapi.json``:
checked below), loaded at import so pytest can parametrize over its operations; the requests go to
the live server's URL (``base_url``). ``schemathesis.pytest.from_fixture``, which would load it from
that URL, does not run under pytest 9 (schemathesis 4.32 sets ``Function._nodeid``, gone in pytest 9).
"""

from __future__ import annotations

import base64
import json
import time
from collections import Counter
from collections.abc import Iterator

import cv2
import httpx
import numpy as np
import pytest
import schemathesis
from prometheus_client import CollectorRegistry
from schemathesis.checks import not_a_server_error

# Where every schemathesis 4 release has the OpenAPI checks (4.32 also re-exports them from schemathesis.checks).
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_schema_conformance,
    status_code_conformance,
)

from model_server.backends.reference import ReferenceBackend
from model_server.decision_schema import ParsedDecision, parse_decision
from model_server.engine import Engine
from model_server.http_api import MAX_BODY_BYTES, MIN_TIMEOUT_S, create_app
from model_server.metrics import ServerMetrics
from services.codec import encode_jpeg
from tests.http_harness import reference_http_server

pytestmark = pytest.mark.timeout(120)

# Cases per operation in schemathesis' fuzzing phase (its examples and coverage phases add their own):
# enough to cover the request schema's branches, small enough for the file to run in well under a minute.
MAX_EXAMPLES = 200
# Any answer slower than this is a stuck worker, not a slow one: the reference backend answers in ms.
REQUEST_TIMEOUT_S = 10.0


# The app only for its schema (its engine never starts); the server below is another instance.
_OPENAPI_DOC = create_app(
    Engine(ReferenceBackend(), "gpu-fuzz", ServerMetrics(CollectorRegistry())), CollectorRegistry()
).openapi()
schema = schemathesis.openapi.from_dict(
    _OPENAPI_DOC,
    # A fixed seed and Hypothesis' derandomize: CI fuzzes the same cases every run; no example database.
    config=schemathesis.Config.from_dict(
        {"seed": 20240917, "generation": {"max-examples": MAX_EXAMPLES, "deterministic": True, "database": "none"}}
    ),
)
# Requests sent per operation, checked after the fuzzing.
_SENT: Counter[str] = Counter()


@pytest.fixture(scope="module")
def server() -> Iterator[str]:
    with reference_http_server("gpu-fuzz") as url:
        yield url


@schemathesis.check
def errors_say_what_is_wrong(
    ctx: schemathesis.CheckContext, response: schemathesis.Response, case: schemathesis.Case
) -> None:
    """Every 4xx carries OpenAI's error shape with a message an operator can read."""
    if not 400 <= response.status_code < 500:
        return
    body = response.json()
    error = body.get("error") if isinstance(body, dict) else None
    assert isinstance(error, dict), f"a {response.status_code} without an 'error' object: {body!r}"
    message = error.get("message")
    assert isinstance(message, str) and message.strip(), f"a {response.status_code} without a message: {body!r}"
    assert error.get("type") == "invalid_request_error", f"a {response.status_code} of type {error.get('type')!r}"


CHECKS = [
    not_a_server_error,
    status_code_conformance,  # every status is declared in the schema (4xx/503/504 with the error model)
    content_type_conformance,
    response_schema_conformance,  # and its body matches what is declared for it
    negative_data_rejection,  # schema-violating requests are refused with a 4xx
    errors_say_what_is_wrong,
    # Not positive_data_acceptance: a schema-valid body with random base64 in image_url is honestly a 400.
]


@schema.parametrize()
def test_fuzzed_requests_get_documented_answers_never_5xx(case: schemathesis.Case, server: str) -> None:
    _SENT[case.operation.label] += 1
    # A request that gets no answer within the timeout raises here: a hung worker fails the test.
    case.call_and_validate(base_url=server, checks=CHECKS, timeout=REQUEST_TIMEOUT_S)


def test_the_fuzzed_schema_is_the_one_the_server_serves(server: str) -> None:
    assert httpx.get(f"{server}/openapi.json", timeout=REQUEST_TIMEOUT_S).json() == _OPENAPI_DOC


def test_every_operation_was_fuzzed() -> None:
    if not _SENT:
        pytest.skip("the fuzzing test was not selected in this run")
    operations = {f"{method.upper()} {path}" for path, ops in _OPENAPI_DOC["paths"].items() for method in ops}
    assert set(_SENT) == operations, _SENT
    # The chat completion has a rich body: its fuzzing phase alone sends MAX_EXAMPLES cases.
    assert _SENT["POST /v1/chat/completions"] >= MAX_EXAMPLES, _SENT


def _frame() -> np.ndarray:
    """A 640×480 BGR frame: orange mucosa with a pink papilla, the shape of an endoscope's view."""
    image = np.full((480, 640, 3), (60, 110, 210), np.uint8)
    cv2.circle(image, (320, 240), 60, (150, 110, 230), -1)
    return image


def _data_url(payload: bytes) -> str:
    return "data:image/jpeg;base64," + base64.b64encode(payload).decode()


def _body(url: str, **extra: object) -> bytes:
    message = {"role": "user", "content": [{"type": "image_url", "image_url": {"url": url}}]}
    return json.dumps({"messages": [message], "stage": "entry", **extra}).encode()


def _declaring(width: int, height: int) -> bytes:
    """A small real JPEG whose frame header (SOF0) is rewritten to declare ``width``×``height``."""
    jpeg = bytearray(encode_jpeg(np.full((16, 16, 3), 128, np.uint8)))
    sof = jpeg.find(b"\xff\xc0")
    assert sof > 0 and jpeg[sof + 5 : sof + 9] == b"\x00\x10\x00\x10", "OpenCV's JPEG has no SOF0 for 16×16"
    jpeg[sof + 5 : sof + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return bytes(jpeg)


def _png() -> bytes:
    ok, buffer = cv2.imencode(".png", _frame())
    assert ok
    return buffer.tobytes()


FRAME_JPEG = encode_jpeg(_frame())


def _post(server: str, content: bytes, content_type: str = "application/json") -> httpx.Response:
    return httpx.post(
        f"{server}/v1/chat/completions",
        content=content,
        headers={"content-type": content_type},
        timeout=REQUEST_TIMEOUT_S,
    )


def _assert_error(response: httpx.Response, status: int, says: str) -> None:
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert says.lower() in error["message"].lower(), error
    assert error["type"] == ("invalid_request_error" if status < 500 else "server_error"), error


@pytest.mark.parametrize(
    ("content", "content_type", "status", "says"),
    [
        # 100 000 messages (3.5 MB, under the body limit): refused by the schema's bound on the list.
        pytest.param(
            json.dumps({"messages": [{"role": "user", "content": "go"}] * 100_000, "stage": "entry"}).encode(),
            "application/json",
            422,
            "at most 32",
            id="huge-messages-list",
        ),
        # Over the body limit: refused from its Content-Length, before it is read.
        pytest.param(
            _body(_data_url(FRAME_JPEG), pad="x" * MAX_BODY_BYTES),
            "application/json",
            413,
            "larger than",
            id="body-over-the-limit",
        ),
        # 100 000 levels of nesting: Python's JSON parser gives up (RecursionError); the answer says why.
        pytest.param(
            b'{"messages": ' + b"[" * 100_000 + b"]" * 100_000 + b', "stage": "entry"}',
            "application/json",
            400,
            "nests too deeply",
            id="deeply-nested-json",
        ),
        pytest.param(
            b'{"messages": "\xff\xfe\xfd", "stage": "entry"}', "application/json", 400, "UTF-8", id="non-utf8-bytes"
        ),
        pytest.param(_body(_data_url(FRAME_JPEG)), "text/plain", 415, "application/json", id="wrong-content-type"),
        # "data:image/jpeg;base64" with no comma: was an IndexError, a 500 (schemathesis cannot guess it).
        pytest.param(_body("data:image/jpeg;base64"), "application/json", 400, "no ','", id="data-url-without-comma"),
        # A JPEG-looking header cut before its frame header, and a real frame cut in its image data: the
        # decoder would fill the rest with grey, and a decision on that image is one the camera never saw.
        pytest.param(_body(_data_url(FRAME_JPEG[:40])), "application/json", 400, "truncated", id="truncated-header"),
        pytest.param(
            _body(_data_url(FRAME_JPEG[: len(FRAME_JPEG) // 2])),
            "application/json",
            400,
            "truncated",
            id="truncated-image-data",
        ),
        pytest.param(_body(_data_url(_declaring(0, 0))), "application/json", 400, "0×0", id="jpeg-of-0x0"),
        # The contract is JPEG; OpenCV would decode a PNG too (and PNG bombs compress better than JPEG ones).
        pytest.param(_body(_data_url(_png())), "application/json", 400, "PNG", id="png-instead-of-jpeg"),
        # Decompression bomb: ~600 bytes declaring 20000×20000 (1.2 GB of BGR). Refused from the header;
        # before the fix the engine's worker decoded it for seconds and every request behind it got 504.
        pytest.param(
            _body(_data_url(_declaring(20_000, 20_000))),
            "application/json",
            413,
            "20000×20000",
            id="decompression-bomb",
        ),
    ],
)
def test_hostile_bodies_get_a_clear_4xx(server: str, content: bytes, content_type: str, status: int, says: str) -> None:
    _assert_error(_post(server, content, content_type), status, says)


def test_a_chunked_body_over_the_limit_is_cut_off(server: str) -> None:
    def chunks() -> Iterator[bytes]:  # no Content-Length: counted as it arrives
        for _ in range(MAX_BODY_BYTES // 65536 + 2):
            yield b" " * 65536

    response = httpx.post(
        f"{server}/v1/chat/completions",
        content=chunks(),
        headers={"content-type": "application/json"},
        timeout=REQUEST_TIMEOUT_S,
    )
    _assert_error(response, 413, "larger than")


def test_a_1x1_jpeg_is_a_format_failure(server: str) -> None:
    # A whole, well-formed JPEG: whether 1×1 pixels can be answered is the backend's call (a VLA's
    # processor may upscale it), and the reference backend says it cannot (it needs 8×8). So it is a
    # 200 format failure carrying the backend's reason, as for any frame the model cannot answer.
    response = _post(server, _body(_data_url(encode_jpeg(np.full((1, 1, 3), 128, np.uint8)))))
    assert response.status_code == 200, response.text
    result = response.json()["bilivla"]
    assert result["status"] == "format_failure" and result["error"], result


def test_a_timeout_too_short_for_any_inference_is_a_422(server: str) -> None:
    # Schemathesis found this one: timeout_s=5e-324 was valid, and its honest answer a certain 504.
    _assert_error(_post(server, _body(_data_url(FRAME_JPEG), timeout_s=1e-6)), 422, f"{MIN_TIMEOUT_S}")


def test_the_worker_still_answers_a_real_frame_after_the_fuzzing(server: str) -> None:
    # Runs last in this module (pytest keeps file order): after everything above, one real frame.
    started = time.monotonic()
    response = _post(server, _body(_data_url(FRAME_JPEG)))
    elapsed = time.monotonic() - started
    assert response.status_code == 200, response.text
    assert elapsed < 3.0, f"a real frame took {elapsed:.2f} s after the fuzzing"
    completion = response.json()
    assert completion["bilivla"]["status"] == "ok", completion["bilivla"]
    parsed = parse_decision(completion["choices"][0]["message"]["content"])
    assert isinstance(parsed, ParsedDecision), parsed
    assert completion["bilivla"]["action"] == parsed.action.value
