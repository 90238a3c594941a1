"""The OpenAI API as the official ``openai`` client meets it, on a tiny Qwen3-VL served from a registry
(real uvicorn, real Zenoh router): stream, n with temperature and seed, max_tokens, model selection,
the model list, and refusals that name the parameter."""

from __future__ import annotations

import base64
import os
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import openai
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from transformers import Qwen3VLForConditionalGeneration

from model_server.backends.tiny_qwen import init_tiny, save_tiny_adapter
from model_server.config import ServerConfig
from model_server.decision_schema import ParsedDecision, parse_decision
from model_server.registry import pack
from model_server.server import ModelServer
from protos import pb
from services.codec import encode_jpeg
from services.processes import free_port
from services.zenoh_session import client_config, open_session, router_config

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

JPEG = encode_jpeg((np.random.default_rng(0).random((480, 640, 3)) * 255).astype(np.uint8))
MESSAGES: Any = [
    {
        "role": "user",
        "content": [
            {"type": "image_url", "image_url": {"url": "data:image/jpeg;base64," + base64.b64encode(JPEG).decode()}},
            {"type": "text", "text": "Find the lumen."},
        ],
    }
]
STAGE = {"stage": "lumen"}


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[openai.OpenAI]:
    work = tmp_path_factory.mktemp("openai")
    init_tiny(work / "base", seed=0)
    save_tiny_adapter(Qwen3VLForConditionalGeneration.from_pretrained(work / "base"), work / "adapter", seed=7)
    root = work / "registry"
    pack(work / "base", root, "bilivla", "1.0")
    pack(work / "adapter", root, "bilivla", "1.1", base=work / "base")
    router_port, http_port = free_port(), free_port()
    router = open_session(router_config(router_port))
    config = ServerConfig(
        server_id="gpu-openai",
        registry=str(root),
        version="bilivla/1.0",
        device="cpu",
        http_port=http_port,
        zenoh=client_config(router_port),
    )
    server = ModelServer(config)
    server.start()
    assert server.host.execute(pb.ModelCommand(op=pb.MODEL_OP_LOAD, version="bilivla/1.1")).ok
    try:
        yield openai.OpenAI(base_url=f"http://127.0.0.1:{http_port}/v1", api_key="unused", max_retries=0)
    finally:
        server.close()
        router.close()


def _is_decision(text: str | None) -> bool:
    return isinstance(parse_decision(text or ""), ParsedDecision)


def test_stream_sends_the_text_while_it_is_decoded(client: openai.OpenAI) -> None:
    """The chunks come as the grammar decoder produces the text: about one piece per decoding step for each
    choice, adding up to what the same request answers unstreamed, and the first piece in the client's
    hands before the server had decoded the last token."""
    whole = client.chat.completions.create(model="bilivla/1.0", messages=MESSAGES, n=2, extra_body=STAGE)
    arrivals: list[tuple[float, Any]] = []
    sent = time.monotonic()
    stream = client.chat.completions.create(
        model="bilivla/1.0",
        messages=MESSAGES,
        n=2,
        stream=True,
        stream_options={"include_usage": True},
        extra_body=STAGE,
    )
    for chunk in stream:
        arrivals.append((time.monotonic(), chunk))
    assert all(c.object == "chat.completion.chunk" for _, c in arrivals)
    for index in (0, 1):
        mine = [(t, c) for t, c in arrivals if c.choices and c.choices[0].index == index]
        pieces = [(t, c.choices[0].delta.content) for t, c in mine if c.choices[0].delta.content]
        text = "".join(piece for _, piece in pieces)
        assert text == whole.choices[index].message.content and _is_decision(text), text
        finish = [c for _, c in mine if c.choices[0].finish_reason]
        assert len(finish) == 1 and finish[0].choices[0].finish_reason == "stop"
        timings = finish[0].model_extra["bilivla"]["timings"]
        assert timings["forward_passes"] > 2, timings
        assert len(pieces) >= timings["forward_passes"] // 2, pieces  # about one piece per decoding step
        # The server's decoding ended (its monotonic clock is this host's) no earlier than this: it received
        # the request after `sent` and then spent these on it. Text sent once decoded would arrive later.
        decoded_by = sent + sum(timings[k] for k in ("queue_s", "preprocess_s", "prefill_s", "decode_s"))
        assert pieces[0][0] < decoded_by, (pieces[0][0] - decoded_by, timings)
    assert arrivals[-1][1].usage is not None and arrivals[-1][1].usage.completion_tokens > 0


def test_n_samples_under_the_grammar_and_the_seed_repeats(client: openai.OpenAI) -> None:
    def ask() -> list[str]:
        out = client.chat.completions.create(
            model="bilivla/1.0", messages=MESSAGES, n=4, temperature=1.0, seed=5, extra_body=STAGE
        )
        assert [c.index for c in out.choices] == [0, 1, 2, 3]
        return [c.message.content or "" for c in out.choices]

    first = ask()
    assert all(_is_decision(text) for text in first), first
    assert len(set(first)) > 1  # sampled: a random model does not repeat itself four times
    assert ask() == first  # the same seed, the same choices
    greedy = client.chat.completions.create(model="bilivla/1.0", messages=MESSAGES, n=2, extra_body=STAGE)
    assert greedy.choices[0].message.content == greedy.choices[1].message.content


def test_max_tokens_cuts_with_finish_reason_length(client: openai.OpenAI) -> None:
    out = client.chat.completions.create(model="bilivla/1.0", messages=MESSAGES, max_tokens=3, extra_body=STAGE)
    assert out.choices[0].finish_reason == "length"
    assert out.usage is not None and out.usage.completion_tokens == 3
    assert not _is_decision(out.choices[0].message.content)


def test_model_selects_a_loaded_version_and_an_unknown_one_is_404(client: openai.OpenAI) -> None:
    versions = {}
    for model in ("bilivla/1.0", "bilivla/1.1", "1.1"):
        out = client.chat.completions.create(model=model, messages=MESSAGES, extra_body=STAGE)
        versions[model] = out.model_extra["bilivla"]["model"]["version"]  # type: ignore[index]
    assert versions == {"bilivla/1.0": "1.0", "bilivla/1.1": "1.1", "1.1": "1.1"}
    with pytest.raises(openai.NotFoundError, match="gpt-4o"):
        client.chat.completions.create(model="gpt-4o", messages=MESSAGES, extra_body=STAGE)
    assert sorted(m.id for m in client.models.list()) == ["bilivla/1.0", "bilivla/1.1"]
    assert client.models.retrieve("bilivla/1.1").id == "bilivla/1.1"
    with pytest.raises(openai.NotFoundError):
        client.models.retrieve("gpt-4o")


@pytest.mark.parametrize(
    ("parameter", "value"),
    [("logprobs", True), ("stop", ["]"]), ("tools", [{"type": "function", "function": {"name": "f"}}])],
)
def test_what_is_not_supported_is_a_400_naming_it(client: openai.OpenAI, parameter: str, value: Any) -> None:
    with pytest.raises(openai.BadRequestError, match=parameter):
        client.chat.completions.create(model="bilivla/1.0", messages=MESSAGES, extra_body=STAGE | {parameter: value})
