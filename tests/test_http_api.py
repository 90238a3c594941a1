"""The HTTP front end on a real uvicorn, driven by the official OpenAI client and by raw requests."""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator

import httpx
import numpy as np
import pytest

from model_server.decision_schema import ParsedDecision, parse_decision
from services.codec import encode_jpeg
from tests.http_harness import reference_http_server

pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def server() -> Iterator[str]:
    with reference_http_server("gpu-http") as url:
        yield url


def _frame_b64() -> str:
    from services.domain import Stage
    from sim.phantom import Phantom

    phantom = Phantom(3)
    image = phantom.render(phantom.start_joints(Stage.ENTRY_NAVIGATION, np.random.default_rng(3)))
    return base64.b64encode(encode_jpeg(image)).decode()


def _messages() -> list[dict[str, object]]:
    from services.domain import Stage

    return [
        {
            "role": "user",
            "content": [
                {"type": "image_url", "image_url": {"url": f"data:image/jpeg;base64,{_frame_b64()}"}},
                {"type": "text", "text": Stage.ENTRY_NAVIGATION.instruction},
            ],
        }
    ]


def test_openai_client_gets_a_decision(server: str) -> None:
    from openai import OpenAI

    client = OpenAI(base_url=f"{server}/v1", api_key="unused", max_retries=0)
    models = client.models.list()
    # One card per loaded version, its id "name/version" (the reference detector is the only one here).
    assert [m.id.split("/")[0] for m in models.data] == ["reference-detector"]
    assert client.models.retrieve(models.data[0].id).id == models.data[0].id
    completion = client.chat.completions.create(
        model="reference-detector",
        messages=_messages(),  # type: ignore[arg-type]
        extra_body={"stage": "entry"},
    )
    content = completion.choices[0].message.content
    assert content is not None
    parsed = parse_decision(content)
    assert isinstance(parsed, ParsedDecision), parsed
    assert parsed.target.value == "papilla"
    extra = completion.model_extra or {}
    assert extra["bilivla"]["status"] == "ok" and extra["bilivla"]["action"] == parsed.action.value
    assert extra["bilivla"]["model"]["name"] == "reference-detector"


def test_a_backend_without_tokens_streams_its_decision_as_one_piece(server: str) -> None:
    from openai import OpenAI

    client = OpenAI(base_url=f"{server}/v1", api_key="unused", max_retries=0)
    messages = _messages()
    whole = client.chat.completions.create(model="", messages=messages, extra_body={"stage": "entry"})  # type: ignore[arg-type]
    chunks = list(
        client.chat.completions.create(model="", messages=messages, stream=True, extra_body={"stage": "entry"})  # type: ignore[arg-type]
    )
    pieces = [c.choices[0].delta.content for c in chunks if c.choices and c.choices[0].delta.content]
    assert pieces == [whole.choices[0].message.content]  # the detector has no tokens to send one by one
    assert [c.choices[0].finish_reason for c in chunks][-1] == "stop"
    assert (chunks[-1].model_extra or {})["bilivla"]["status"] == "ok"


def test_health_ready_metrics(server: str) -> None:
    assert httpx.get(f"{server}/health").json() == {"status": "ok"}
    ready = httpx.get(f"{server}/ready")
    assert ready.status_code == 200 and ready.json()["status"] == "ready"
    text = httpx.get(f"{server}/metrics").text
    assert "bilivla_server_requests_total" in text and "bilivla_server_model_info" in text


def _post(server: str, body: object) -> httpx.Response:
    return httpx.post(
        f"{server}/v1/chat/completions",
        content=json.dumps(body),
        headers={"content-type": "application/json"},
        timeout=10,
    )


def _message(url: str, text: str = "go") -> list[dict[str, object]]:
    return [
        {"role": "user", "content": [{"type": "image_url", "image_url": {"url": url}}, {"type": "text", "text": text}]}
    ]


@pytest.mark.parametrize(
    ("body", "status", "says"),
    [
        ({"messages": _message("data:image/jpeg;base64,AAAA")}, 422, "stage"),
        ({"messages": _message("data:image/jpeg;base64,AAAA"), "stage": "duodenum"}, 422, "stage"),
        ({"messages": _message("data:image/jpeg;base64,%%%"), "stage": "entry"}, 400, "base64"),
        ({"messages": _message("https://example.org/frame.jpg"), "stage": "entry"}, 400, "not fetched"),
        (
            {
                "messages": _message("data:image/jpeg;base64," + base64.b64encode(b"not a jpeg").decode()),
                "stage": "entry",
            },
            400,
            "JPEG",
        ),
        ({"messages": [{"role": "user", "content": "no image"}], "stage": "entry"}, 400, "exactly one image_url"),
        ({"messages": [], "stage": "entry"}, 422, "messages"),
        ({"messages": [{"role": "system", "content": "x"}], "stage": "lumen"}, 400, "no user message"),
        ("not an object", 422, ""),
    ],
)
def test_bad_input_is_a_clear_4xx(server: str, body: object, status: int, says: str) -> None:
    response = _post(server, body)
    assert response.status_code == status, response.text
    assert says.lower() in response.json()["error"]["message"].lower()
